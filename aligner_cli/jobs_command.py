"""`aligner jobs submit|list|show|wait|fetch|approve|retry|cancel|reupload`: the job service's
client, over its REST API only (``--url``/``ALIGNER_URL``, ``--key``/``ALIGNER_API_KEY``).

``wait`` (and ``submit --wait``) follows the job until it settles, the state changes on stderr,
and exits as the engine's commands do: 0 done, 3 needs review, 4 failed or cancelled; 2 is a
request the service refused (bad input, key, unknown job, action not allowed now), 1 a service
that cannot be reached or an error of its own. ``--json`` prints the service's own answer.
Only the standard library is imported here; httpx is imported by the commands.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from aligner_cli.main import EXIT_BAD_INPUT, EXIT_BY_STATUS, EXIT_ERROR, EXIT_OK

if TYPE_CHECKING:
    import httpx

API = "/api/v1"
DEFAULT_URL = "http://127.0.0.1:8000"
# The operator actions of the service (services.jobs.actions.ACTIONS; a test keeps them equal).
ACTIONS = {
    "approve": "approve a job that needs review (it goes on to the robot)",
    "retry": "run a failed or cancelled job again",
    "cancel": "cancel a job",
    "reupload": "upload a done job's module to its controller again",
}
# The states a job waits in for no one but a person, and what each means as an exit code.
SETTLED = {"done": "ok", "needs_review": "needs_review", "failed": "failed", "cancelled": "failed"}


class ClientError(Exception):
    """A request that did not give the answer wanted; ``code`` is the command's exit code."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class JobsClient:
    """The few calls the commands make, errors turned into :class:`ClientError`."""

    def __init__(self, url: str, key: str, timeout_s: float = 60.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        self.http = httpx.Client(
            base_url=self.url,
            headers={"Authorization": f"Bearer {key}", "Accept": "application/json"},
            timeout=timeout_s,
        )

    def close(self) -> None:
        self.http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        import httpx

        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ClientError(f"cannot reach the service at {self.url}: {exc}", EXIT_ERROR) from exc
        if response.status_code >= 400:
            raise ClientError(_problem_text(response), _exit_code_of(response.status_code))
        return response

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    def job(self, job_id: str) -> dict[str, Any]:
        return dict(self.json("GET", f"{API}/jobs/{job_id}"))


def _exit_code_of(status: int) -> int:
    # 4xx: the service refused what was asked (fix the request); 5xx: the service's trouble.
    return EXIT_BAD_INPUT if status < 500 else EXIT_ERROR


def _problem_text(response: httpx.Response) -> str:
    """One line from an RFC 9457 problem (``detail`` names every field that is wrong)."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and (body.get("detail") or body.get("title")):
        slug = str(body.get("type", "")).rsplit("/", 1)[-1]
        kind = f" {slug}" if slug and slug != "about:blank" else ""
        return f"HTTP {response.status_code}{kind}: {body.get('detail') or body.get('title')}"
    return f"HTTP {response.status_code}: {response.text[:200] or response.reason_phrase}"


def _client(args: argparse.Namespace) -> JobsClient:
    if not args.key:
        raise ClientError("no API key: pass --key KEY or set ALIGNER_API_KEY", EXIT_BAD_INPUT)
    return JobsClient(args.url, args.key)


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2, sort_keys=True))


def _run(args: argparse.Namespace, command: Any) -> int:
    """Runs ``command(client, args)``; a ClientError is one line on stderr and its exit code."""
    try:
        client = _client(args)
        try:
            return int(command(client, args))
        finally:
            client.close()
    except ClientError as exc:
        print(f"aligner: error: {exc}", file=sys.stderr)
        return exc.code


# --- the commands ------------------------------------------------------------------------


def cmd_submit(args: argparse.Namespace) -> int:
    return _run(args, _submit)


def _submit(client: JobsClient, args: argparse.Namespace) -> int:
    fields = {
        "order_id": args.order_id, "case_id": args.case_id, "arch": args.arch,
        "stage": str(args.stage), "cell": args.cell, "controller": args.controller,
        "priority": None if args.priority is None else str(args.priority),
        "callback_url": args.callback_url,
    }  # fmt: skip
    data = {name: value for name, value in fields.items() if value is not None}
    headers = {"Idempotency-Key": args.idempotency_key} if args.idempotency_key else {}
    try:
        with args.model.open("rb") as model, args.curve.open("rb") as curve:
            job = client.json(
                "POST",
                f"{API}/jobs",
                data=data,
                files={"model": (args.model.name, model), "curve": (args.curve.name, curve)},
                headers=headers,
            )
    except OSError as exc:
        raise ClientError(f"cannot read {exc.filename}: {exc.strerror}", EXIT_BAD_INPUT) from exc
    if not args.wait:
        if args.json:
            _print_json(job)
        else:
            print(job["id"])
            print(f"submitted job {job['id']} ({job['state']})", file=sys.stderr)
        return EXIT_OK
    print(f"submitted job {job['id']}", file=sys.stderr)
    return _follow(client, job["id"], args)


def cmd_list(args: argparse.Namespace) -> int:
    return _run(args, _list)


def _list(client: JobsClient, args: argparse.Namespace) -> int:
    params: list[tuple[str, str]] = [("state", s) for s in args.state or ()]
    for name in ("order_id", "case_id", "controller"):
        if getattr(args, name):
            params.append((name, getattr(args, name)))
    params.append(("limit", str(args.limit)))
    page = client.json("GET", f"{API}/jobs", params=params)
    if args.json:
        _print_json(page)
        return EXIT_OK
    print(f"{'job':<28} {'state':<13} {'order':<16} {'case':<16} arch   stage  created")
    for job in page["items"]:
        print(
            f"{job['id']:<28} {job['state']:<13} {job['order_id']:<16} {job['case_id']:<16} "
            f"{job['arch']:<6} {job['stage']:<6} {job['created_at'][:19]}"
        )
    if page.get("next_cursor"):
        print("(more: narrow the filter or raise --limit)", file=sys.stderr)
    return EXIT_OK


def cmd_show(args: argparse.Namespace) -> int:
    return _run(args, _show)


def _show(client: JobsClient, args: argparse.Namespace) -> int:
    job = client.job(args.job_id)
    uploads = client.json("GET", f"{API}/jobs/{args.job_id}/uploads")
    if args.json:
        _print_json({**job, "uploads": uploads})
    else:
        _print_job(client, job, uploads)
    return EXIT_OK


def cmd_wait(args: argparse.Namespace) -> int:
    return _run(args, lambda client, a: _follow(client, a.job_id, a))


def _follow(client: JobsClient, job_id: str, args: argparse.Namespace) -> int:
    """Polls the job until it settles; each change of its state or progress on stderr."""
    started = time.monotonic()
    deadline = started + args.timeout if args.timeout else None
    last: tuple[Any, ...] | None = None
    unreachable = False
    while True:
        try:
            job = client.job(job_id)
            unreachable = False
        except ClientError as exc:
            # A service that restarts is no reason to stop following; a refusal is.
            if exc.code != EXIT_ERROR:
                raise
            if not unreachable:
                print(f"aligner: {exc}; trying again", file=sys.stderr)
            unreachable = True
            job = None
        if job is not None:
            progress = job.get("progress") or {}
            now = (job["state"], progress.get("stage"), int(progress.get("percent") or 0),
                   job.get("upload_state"))  # fmt: skip
            if now != last:
                elapsed = time.monotonic() - started
                print(f"[{elapsed:6.1f}s] {_progress_line(job)}", file=sys.stderr)
                last = now
            if job["state"] in SETTLED:
                break
        if deadline is not None and time.monotonic() >= deadline:
            state = job["state"] if job is not None else "unknown (service unreachable)"
            raise ClientError(f"job {job_id} still {state} after {args.timeout:g} s", EXIT_ERROR)
        time.sleep(args.interval)
    if args.json:
        _print_json(job)
    else:
        _print_job(client, job, client.json("GET", f"{API}/jobs/{job_id}/uploads"))
    return EXIT_BY_STATUS[SETTLED[job["state"]]]


def _progress_line(job: dict[str, Any]) -> str:
    progress = job.get("progress") or {}
    parts = [f"job {job['id']}: {job['state']}"]
    if job["state"] not in SETTLED and progress.get("stage"):
        parts.append(f"({progress['stage']} {progress.get('percent', 0):.0f}%)")
    if job.get("upload_state") and job["state"] in ("ready", "uploading"):
        parts.append(f"upload {job['upload_state']}")
    return " ".join(parts)


def cmd_fetch(args: argparse.Namespace) -> int:
    return _run(args, _fetch)


def _fetch(client: JobsClient, args: argparse.Namespace) -> int:
    """Downloads the job's outputs (or the named artifacts), each checked against its SHA-256
    and written whole or not at all."""
    job = client.job(args.job_id)
    artifacts = {a["name"]: a for a in job["artifacts"]}
    if args.names:
        unknown = [n for n in args.names if n not in artifacts]
        if unknown:
            raise ClientError(
                f"job {job['id']} has no artifact {', '.join(unknown)} "
                f"(it has: {', '.join(artifacts) or 'none'})",
                EXIT_BAD_INPUT,
            )
        wanted = [artifacts[n] for n in args.names]
    else:
        wanted = [a for a in artifacts.values() if args.all or a["kind"] != "input"]
    if not wanted:
        raise ClientError(f"job {job['id']} ({job['state']}) has no outputs yet", EXIT_BAD_INPUT)
    args.out.mkdir(parents=True, exist_ok=True)
    written = [_download(client, artifact, args.out) for artifact in wanted]
    if args.json:
        _print_json(written)
    else:
        for item in written:
            print(item["path"])
    return EXIT_OK


def _download(client: JobsClient, artifact: dict[str, Any], out: Path) -> dict[str, Any]:
    import httpx

    target = out / Path(artifact["name"]).name  # never outside --out, whatever the name
    digest = hashlib.sha256()
    with tempfile.NamedTemporaryFile(dir=out, prefix=f".{target.name}.", delete=False) as tmp:
        try:
            with client.http.stream("GET", artifact["url"]) as response:
                if response.status_code >= 400:
                    response.read()
                    raise ClientError(_problem_text(response), _exit_code_of(response.status_code))
                for chunk in response.iter_bytes():
                    digest.update(chunk)
                    tmp.write(chunk)
            if digest.hexdigest() != artifact["sha256"]:
                raise ClientError(
                    f"{artifact['name']}: the bytes received do not match its SHA-256",
                    EXIT_ERROR,
                )
        except httpx.TransportError as exc:
            Path(tmp.name).unlink(missing_ok=True)
            message = f"download of {artifact['name']} broke off: {exc}"
            raise ClientError(message, EXIT_ERROR) from exc
        except BaseException:
            Path(tmp.name).unlink(missing_ok=True)
            raise
    os.replace(tmp.name, target)
    return {"name": artifact["name"], "path": str(target), "size": artifact["size"],
            "sha256": artifact["sha256"]}  # fmt: skip


def cmd_action(args: argparse.Namespace) -> int:
    return _run(args, _action)


def _action(client: JobsClient, args: argparse.Namespace) -> int:
    job = client.json("POST", f"{API}/jobs/{args.job_id}/{args.action}")
    if args.json:
        _print_json(job)
    else:
        print(f"job {job['id']}: {job['state']}")
    return EXIT_OK


def _print_job(client: JobsClient, job: dict[str, Any], uploads: list[dict[str, Any]]) -> None:
    print(f"job {job['id']}: {job['state']}")
    print(
        f"  order {job['order_id']}  case {job['case_id']}  {job['arch']} arch  "
        f"stage {job['stage']}  priority {job['priority']}"
    )
    reg = job.get("registration")
    if reg:
        scores = reg.get("scores") or {}
        mean, p95 = scores.get("mean_mm"), scores.get("p95_mm")
        numbers = f"  mean {mean:.3f} mm  p95 {p95:.3f} mm" if mean is not None else ""
        print(f"  registration {reg['status']}{numbers}")
    if job.get("path_status"):
        cycle = (job.get("toolpath") or {}).get("cycle_time_s")
        print(f"  path {job['path_status']}" + (f"  cycle {cycle:.1f} s" if cycle else ""))
    if job.get("error"):
        print(f"  error ({job['error'].get('kind')}): {job['error']['message']}")
    if job.get("controller"):
        print(f"  controller {job['controller']}  upload {job.get('upload_state') or '-'}")
    for upload in uploads:
        where = upload.get("remote_path") or "-"
        result = upload.get("result") or "in progress"
        print(f"  upload #{upload['attempt']} to {upload['controller']}: {where} ({result})")
    for artifact in job.get("artifacts") or ():
        if artifact["kind"] != "input":
            print(f"  artifact {artifact['name']} ({artifact['size']} bytes)")
    print(f"  dashboard {client.url}/dashboard/jobs/{job['id']}")


# --- the parser --------------------------------------------------------------------------


def _connection_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--url",
        default=os.environ.get("ALIGNER_URL", DEFAULT_URL),
        help=f"the service (default: $ALIGNER_URL or {DEFAULT_URL})",
    )
    common.add_argument(
        "--key",
        default=os.environ.get("ALIGNER_API_KEY"),
        help="API key (default: $ALIGNER_API_KEY)",
    )
    common.add_argument("--json", action="store_true", help="print the service's answer as JSON")
    return common


def _wait_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--timeout", type=float, default=0, metavar="S", help="give up after S seconds (exit 1)"
    )
    parser.add_argument(
        "--interval", type=float, default=0.5, metavar="S", help="poll every S seconds"
    )


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    common = [_connection_options()]
    jobs = subparsers.add_parser(
        "jobs",
        help="submit and follow jobs on a running service (REST API)",
        description="The job service's client. Exit codes of wait: 0 done, 3 needs review, "
        "4 failed or cancelled; 2 refused by the service, 1 service unreachable.",
    )
    sub = jobs.add_subparsers(dest="jobs_command", metavar="ACTION", required=True)

    submit = sub.add_parser("submit", parents=common, help="submit a job (model + trim line)")
    submit.add_argument("model", type=Path, help="dental model (.stl .ply .obj .pcd .xyz .3mf)")
    submit.add_argument("curve", type=Path, help="trim line (.csv .txt .xyz .pts .json ...)")
    submit.add_argument("--order-id", required=True)
    submit.add_argument("--case-id", required=True)
    submit.add_argument("--arch", required=True, choices=("upper", "lower"))
    submit.add_argument("--stage", required=True, type=int, help="aligner stage number")
    submit.add_argument("--cell", help="cell profile name (default: the service's)")
    submit.add_argument("--controller", help="controller to upload the module to")
    submit.add_argument("--priority", type=int, help="0 most urgent ... 9 least (default 5)")
    submit.add_argument("--callback-url", help="webhook for the job's end states")
    submit.add_argument(
        "--idempotency-key", help="the same key again returns the first job, not a new one"
    )
    submit.add_argument("--wait", action="store_true", help="follow the job until it settles")
    _wait_options(submit)
    submit.set_defaults(handler=cmd_submit)

    listing = sub.add_parser("list", parents=common, help="list jobs, newest first")
    listing.add_argument("--state", action="append", help="only this state (repeatable)")
    listing.add_argument("--order-id")
    listing.add_argument("--case-id")
    listing.add_argument("--controller")
    listing.add_argument("--limit", type=int, default=50)
    listing.set_defaults(handler=cmd_list)

    show = sub.add_parser("show", parents=common, help="a job's state, results and uploads")
    show.add_argument("job_id")
    show.set_defaults(handler=cmd_show)

    wait = sub.add_parser("wait", parents=common, help="follow a job until it settles")
    wait.add_argument("job_id")
    _wait_options(wait)
    wait.set_defaults(handler=cmd_wait)

    fetch = sub.add_parser("fetch", parents=common, help="download a job's outputs")
    fetch.add_argument("job_id")
    fetch.add_argument("names", nargs="*", help="artifact names (default: every output)")
    fetch.add_argument("--out", type=Path, default=Path("."), help="directory (default: .)")
    fetch.add_argument("--all", action="store_true", help="the inputs too")
    fetch.set_defaults(handler=cmd_fetch)

    for name, help_text in ACTIONS.items():
        action = sub.add_parser(name, parents=common, help=help_text)
        action.add_argument("job_id")
        action.set_defaults(handler=cmd_action, action=name)
