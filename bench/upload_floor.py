"""The least a server must do to accept an upload durably: the floor for bench/service_load.py.

A bare ASGI app (no framework, no multipart parsing, no database, no broker) that reads the
request body as it streams in, SHA-256s it, writes it to a file and fsyncs it before answering
202. Served by the same uvicorn with the same processes and hit by the same clients with the
same bodies, it shows what this machine allows, so the service's latencies read as a ratio.

    uvicorn --app-dir bench upload_floor:app   (FLOOR_DIR: where the files go)
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import tempfile
from typing import Any

DIRECTORY = os.environ.get("FLOOR_DIR", tempfile.gettempdir())


async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
    if scope["type"] != "http":
        return
    digest = hashlib.sha256()
    fd, path = tempfile.mkstemp(dir=DIRECTORY)
    try:
        more = True
        while more:
            message = await receive()
            chunk = message.get("body", b"")
            digest.update(chunk)
            os.write(fd, chunk)
            more = message.get("more_body", False)
        await asyncio.to_thread(os.fsync, fd)
    finally:
        os.close(fd)
        os.unlink(path)
    body = json.dumps({"sha256": digest.hexdigest()}).encode()
    await send({"type": "http.response.start", "status": 202,
                "headers": [(b"content-type", b"application/json")]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})
