"""Chaos, the long run: many jobs through `aligner serve` while the compute worker's pool
and main processes are SIGKILLed again and again (``tests/e2e/test_chaos.py`` is the short
version in the suite). Prints what every job became and how long the run took.

    PYTHONPATH=. python bench/chaos.py --jobs 40 --kills 30 [--redis-url ... --postgres-url ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.conftest import DENTAL_DIR
from tests.support.chaos import check_report, run_chaos, running_service
from tests.support.processes import write_case


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=40)
    parser.add_argument("--kills", type=int, default=30)
    parser.add_argument("--every", type=float, default=1.5, help="mean seconds between kills")
    parser.add_argument("--main-every", type=int, default=4, help="every Nth kill: main process")
    parser.add_argument("--max-attempts", type=int, default=3)
    parser.add_argument("--settle", type=float, default=900)
    parser.add_argument("--postgres-url", help="a migrated, empty database (else embedded)")
    parser.add_argument("--redis-url", help="a Redis database of the run's own")
    args = parser.parse_args()
    env = {}
    if args.postgres_url:
        env["ALIGNER_DATABASE_URL"] = args.postgres_url
    if args.redis_url:
        env["ALIGNER_BROKER_URL"] = args.redis_url
        # Redis restores a killed worker's reserved messages only after its visibility
        # timeout; the sweep re-sends those queued jobs sooner (embedded: the supervisor
        # hands them out again at once).
        env["ALIGNER_REQUEUE_AFTER_S"] = "10"
    with tempfile.TemporaryDirectory(prefix="aligner-chaos-") as tmp:
        case = write_case(DENTAL_DIR / "iosseg_003_upper.ply", Path(tmp) / "case", seed=3)
        with running_service(Path(tmp), max_attempts=args.max_attempts, **env) as service:
            report = run_chaos(
                service, *case, jobs=args.jobs, kills=args.kills, every_s=args.every,
                main_every=args.main_every, settle_s=args.settle,
            )  # fmt: skip
            problems = check_report(report, max_attempts=args.max_attempts)
            mains = sum(1 for k in report.kills if k[1] == "main")
            print(f"jobs {len(report.submitted)}; kills {len(report.kills)} ({mains} main)")
            print(f"jobs a kill landed on (taken over or failed at the cap): {len(report.hit())}")
            print(f"end states {report.counts()}; {report.elapsed_s:.0f} s in all")
            print(f"/readyz after: {service.ready()}")
            for problem in problems:
                print("PROBLEM", problem)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
