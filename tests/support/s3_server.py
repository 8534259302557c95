"""A real S3 API server process on loopback, for the tests and the benches: moto's S3 service,
served by cheroot (CherryPy's WSGI server).

Not ``moto_server``, for two reasons that cost the machine's shared cores in every job the
benches measure. It serves every AWS service and, on every request, lists moto's package
directory to find out which one is asked for. Its werkzeug development server also closes the
connection after every answer, so each request opens a new TCP connection. A production S3
server (AWS, MinIO, Ceph) keeps connections alive. Here moto's S3 application alone is served,
by a server that keeps them alive. The client side, boto3 over HTTP, is production's own.

    python -m tests.support.s3_server --port 9000
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tests.support.processes import REPO_ROOT, free_port, port_open, terminate

# Threads answering requests; an idle kept-alive connection holds none.
THREADS = 16


def serve(host: str, port: int) -> None:
    """Serve moto's S3 API on ``host:port`` until SIGTERM or SIGINT."""
    from cheroot import wsgi
    from moto.moto_server.werkzeug_app import create_backend_app

    server = wsgi.Server((host, port), create_backend_app("s3"), numthreads=THREADS)

    def stop(signum: int, frame: Any) -> None:
        server.stop()
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    server.start()


@contextlib.contextmanager
def running(log: Path, timeout_s: float = 30.0) -> Iterator[tuple[str, int]]:
    """The server as a process of its own, its output into ``log``: yields (endpoint URL,
    pid) once it listens; stopped afterwards. RuntimeError naming the log if it does not
    start."""
    port = free_port()
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tests.support.s3_server", "--port", str(port)],
            cwd=REPO_ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + timeout_s
        while not port_open("127.0.0.1", port):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the S3 server did not start (log: {log})")
            time.sleep(0.1)
        yield f"http://127.0.0.1:{port}", proc.pid
    finally:
        terminate(proc, timeout=10)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args(argv)
    serve(args.host, args.port)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
