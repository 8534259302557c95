"""The multi-host rehearsal, the long run: the API, two compute workers and the robot gateway as
separate processes sharing only PostgreSQL, Redis and an S3 API server, 50 jobs, one worker
SIGKILLed while it holds a job. It runs the suite's own test (``tests/e2e/test_multihost.py``,
14 jobs there) with ``ALIGNER_REHEARSAL_JOBS`` set, so both sizes check the same things: every
job ends once, the killed worker's job completes on the other, artifacts come from the bucket,
every module reaches the mocked controller.

Needs what the suite needs (PostgreSQL on 127.0.0.1:5432, Redis, ../shared's scans):

    .venv/bin/python bench/multihost.py [--jobs 50] [extra pytest arguments]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=50, help="jobs submitted (2-200)")
    args, pytest_args = parser.parse_known_args()
    env = {**os.environ, "ALIGNER_REHEARSAL_JOBS": str(args.jobs)}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    command = [
        sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=1",
        "tests/e2e/test_multihost.py", *pytest_args,
    ]  # fmt: skip
    return subprocess.call(command, cwd=REPO, env=env)


if __name__ == "__main__":
    raise SystemExit(main())
