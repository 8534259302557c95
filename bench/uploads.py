"""Upload throughput: N uploads to 4 mocked controllers (FTP, SFTP, RWS 1.0, RWS 2.0).

Runs the real safe protocol (temp name, read back, SHA-256, rename; loadmod with mastership on
RWS) through the real transports and the per-controller lock, against four
``aligner mock-controller`` processes (one per protocol, so the controllers do not share this
process's CPU). Two runs in the same session: a sequential baseline (one upload at a time,
round-robin over the controllers) and the parallel run (one worker per controller, as the
gateway does: many controllers in parallel, one upload at a time on each). Prints uploads/min,
p50/p95 duration of one upload (lock wait included) and the ratio to the baseline.

    .venv/bin/python bench/uploads.py [--uploads 100] [--lines 2000]
"""

from __future__ import annotations

import argparse
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from services.robot_gateway.locks import file_controller_lock  # noqa: E402
from services.robot_gateway.service import transport_class  # noqa: E402
from services.robot_gateway.transport import Endpoint, TlsPolicy  # noqa: E402
from services.robot_gateway.uploader import RetryPolicy, UploadTarget, upload_module  # noqa: E402

PROTOCOLS = ("ftp", "sftp", "rws1", "rws2")
REMOTE_DIRS = {"ftp": "/trim", "sftp": "/trim", "rws1": "$home/trim", "rws2": "$home/trim"}


def module_text(name: str, lines: int) -> str:
    body = "".join(f"    WaitTime 0.{i % 10};\n" for i in range(lines))
    return f"MODULE {name}\n  PROC main()\n{body}  ENDPROC\nENDMODULE\n"


class MockProcess:
    """``aligner mock-controller --protocols P`` in a subprocess; reads its port and pin."""

    def __init__(self, protocol: str, home: Path) -> None:
        self.protocol = protocol
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aligner_cli", "mock-controller", "--protocols", protocol,
             "--home", str(home)],
            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        text = ""
        assert self.proc.stdout is not None
        while "Ctrl-C" not in text:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"mock-controller {protocol} did not start: {text}")
            text += line
        match = re.search(rf"{protocol}\s+\S+://127\.0\.0\.1:(\d+)(?:.*SHA-256 (\w+))?", text)
        assert match, text
        self.port = int(match.group(1))
        self.fingerprint = match.group(2)

    def endpoint(self) -> Endpoint:
        return Endpoint(
            "127.0.0.1", self.port, "Default User", "robotics",
            tls=TlsPolicy(fingerprint_sha256=self.fingerprint),
        )  # fmt: skip

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=20)


# All names the bench gives its modules (B0000, B0001, ...), so each run may unload the others.
BENCH_MODULE_NAMES = frozenset(f"B{k:04d}" for k in range(10_000))


def upload_one(mock: MockProcess, i: int, lines: int, lock_dir: Path) -> tuple[float, bool]:
    cls = transport_class(mock.protocol)
    endpoint = mock.endpoint()
    target = UploadTarget(
        controller=f"bench-{mock.protocol}", protocol=mock.protocol,
        remote_dir=REMOTE_DIRS[mock.protocol], load=cls.can_load,
        # Every bench module has its own PROC main: the gateway unloads the earlier ones.
        owned_module_prefix="B", owned_modules=BENCH_MODULE_NAMES,
    )  # fmt: skip
    name = f"B{i:04d}"
    start = time.perf_counter()
    outcome = upload_module(
        lambda: cls(endpoint), target, name, module_text(name, lines),
        policy=RetryPolicy(max_attempts=3, base_delay_s=0.1),
        lock=lambda: file_controller_lock(lock_dir, target.controller, wait_s=600),
    )  # fmt: skip
    return time.perf_counter() - start, outcome.ok


def summary(durations: list[float], failures: int, wall: float) -> dict[str, float]:
    ordered = sorted(durations)
    return {
        "n": len(ordered),
        "wall_s": wall,
        "per_min": 60.0 * len(ordered) / wall,
        "p50_s": statistics.median(ordered),
        "p95_s": ordered[max(0, round(0.95 * len(ordered)) - 1)],
        "failures": failures,
    }


def run_sequential(mocks: list[MockProcess], n: int, lines: int, lock_dir: Path) -> dict:
    durations, failures = [], 0
    start = time.perf_counter()
    for i in range(n):
        duration, ok = upload_one(mocks[i % len(mocks)], i, lines, lock_dir)
        durations.append(duration)
        failures += not ok
    return summary(durations, failures, time.perf_counter() - start)


def run_parallel(mocks: list[MockProcess], n: int, lines: int, lock_dir: Path) -> dict:
    durations: list[float] = []
    failures = [0]
    guard = threading.Lock()

    def worker(k: int) -> None:
        for i in range(k, n, len(mocks)):
            duration, ok = upload_one(mocks[k], n + i, lines, lock_dir)
            with guard:
                durations.append(duration)
                failures[0] += not ok

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(len(mocks))]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return summary(durations, failures[0], time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--uploads", type=int, default=100)
    parser.add_argument("--lines", type=int, default=2000, help="lines per module")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-uploads-") as tmp:
        mocks = [MockProcess(p, Path(tmp) / p) for p in PROTOCOLS]
        lock_dir = Path(tmp) / "locks"
        try:
            size = len(module_text("B0000", args.lines))
            print(f"{args.uploads} uploads of a {size / 1024:.0f} KiB module over "
                  f"{', '.join(PROTOCOLS)} (loadmod on RWS); mocks in 4 processes")  # fmt: skip
            baseline = run_sequential(mocks, args.uploads, args.lines, lock_dir)
            parallel = run_parallel(mocks, args.uploads, args.lines, lock_dir)
            alone = {
                m.protocol: run_sequential([m], max(4, args.uploads // 10), args.lines, lock_dir)
                for m in mocks
            }
        finally:
            for mock in mocks:
                mock.stop()
    header = (
        f"{'run':<30} {'n':>4} {'uploads/min':>11} {'p50 s':>7} {'p95 s':>7} {'wall s':>7} "
        f"{'fail':>4} {'x base':>6}"
    )
    print(header)
    print("-" * len(header))
    rows = [("sequential (baseline)", baseline), (f"parallel, {len(mocks)} controllers", parallel)]
    rows += [(f"  {p} only, sequential", r) for p, r in alone.items()]
    for label, r in rows:
        ratio = r["per_min"] / baseline["per_min"]
        print(
            f"{label:<30} {int(r['n']):>4} {r['per_min']:>11.0f} {r['p50_s']:>7.3f} "
            f"{r['p95_s']:>7.3f} {r['wall_s']:>7.1f} {int(r['failures']):>4} {ratio:>6.2f}"
        )
    return 1 if baseline["failures"] or parallel["failures"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
