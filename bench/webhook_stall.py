"""Slow webhook receivers against the sweep: how long the other webhooks and a lost message wait.

The scenario of the report: receivers that drip their answer a byte every 4 s (each read well
within the 5 s per-read timeout). With the default settings (deadline 10 s, 4 deliveries in
flight) a real Sweeper thread on an embedded SQLite database sends the webhooks of ``--slow``
such jobs and of ``--fast`` jobs whose receiver answers at once, and re-sends one lost message.
Reported: when each fast webhook arrived and when the lost message was re-sent, against a
baseline measured in the same run (the same fast webhooks with no slow receiver), and when
each slow delivery was cut (receiver side).

    .venv/bin/python bench/webhook_stall.py [--slow 3] [--fast 5] [--drip 4]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from sqlalchemy import update  # noqa: E402

from services.common.db import make_engine, make_session_factory, upgrade_to_head  # noqa: E402
from services.common.models import Job, utcnow  # noqa: E402
from services.common.settings import BaseServiceSettings  # noqa: E402
from services.common.storage import LocalArtifactStore  # noqa: E402
from services.jobs import messages, sweep  # noqa: E402
from tests.support import jobs as factory  # noqa: E402
from tests.support.fixtures import Sent  # noqa: E402
from tests.support.processes import wait_for  # noqa: E402
from tests.support.receivers import DrippingReceiver, Receiver  # noqa: E402


def run(slow_n: int, fast_n: int, drip_s: float, work: Path) -> dict[str, object]:
    url = f"sqlite:///{work / 'aligner.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    sessions = make_session_factory(engine)
    store = LocalArtifactStore(work / "artifacts")
    settings = BaseServiceSettings(
        data_dir=work, sweep_interval_s=0.2, callback_allow="127.0.0.0/8"
    )
    sent = Sent()
    slow = [DrippingReceiver(interval_s=drip_s) for _ in range(slow_n)]
    fast = [Receiver() for _ in range(fast_n)]
    try:
        for i, receiver in enumerate(slow):
            job = factory.submit(sessions, store, order_id=f"SLOW-{i}", callback_url=receiver.url)
            factory.fail(sessions, job, "bad")
        sweeper = sweep.Sweeper(sessions, settings, sent)
        sweeper.start()
        if slow:
            wait_for(lambda: all(r.requests for r in slow), 30, "the slow deliveries to start")
        started = time.monotonic()
        for i, receiver in enumerate(fast):
            job = factory.submit(sessions, store, order_id=f"FAST-{i}", callback_url=receiver.url)
            factory.fail(sessions, job, "bad")
        lost = factory.submit(sessions, store, order_id="LOST")
        with sessions() as s:
            hour_ago = utcnow() - dt.timedelta(hours=1)  # its message lost long ago
            s.execute(update(Job).where(Job.id == lost).values(enqueued_at=hour_ago))
            s.commit()
        arrived: dict[int, float] = {}
        requeued_s = None
        while len(arrived) < fast_n or requeued_s is None:
            now = time.monotonic() - started
            for i, receiver in enumerate(fast):
                if receiver.received and i not in arrived:
                    arrived[i] = now
            if requeued_s is None and (messages.REGISTER_TASK, lost) in [x[:2] for x in sent]:
                requeued_s = now
            if now > 120:
                raise SystemExit("gave up after 120 s")
            time.sleep(0.01)
        for receiver in slow:
            receiver.cut.wait(60)
        sweeper.stop()
        return {
            "fast_webhooks_max_s": round(max(arrived.values(), default=0.0), 3),
            "lost_message_resent_s": round(requeued_s, 3),
            "slow_cut_after_s": [
                None if r.cut_after_s is None else round(r.cut_after_s, 2) for r in slow
            ],
        }
    finally:
        for r in [*slow, *fast]:
            r.close()
        engine.dispose()


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--slow", type=int, default=3, help="dripping receivers")
    parser.add_argument("--fast", type=int, default=5, help="receivers that answer at once")
    parser.add_argument("--drip", type=float, default=4.0, help="seconds between bytes")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        baseline = run(0, args.fast, args.drip, Path(a))
        loaded = run(args.slow, args.fast, args.drip, Path(b))
    fast_s = loaded["fast_webhooks_max_s"], baseline["fast_webhooks_max_s"]
    ratio = float(fast_s[0]) / max(float(fast_s[1]), 1e-3)  # type: ignore[arg-type]
    used = BaseServiceSettings(data_dir=Path(tempfile.gettempdir()))
    print(json.dumps({"settings": {"webhook_timeout_s": used.webhook_timeout_s,
                                   "webhook_deadline_s": used.webhook_deadline_s,
                                   "webhook_concurrency": used.webhook_concurrency,
                                   "drip_s": args.drip},
                      "baseline_no_slow_receiver": baseline, "with_slow_receivers": loaded,
                      "fast_webhooks_ratio": round(ratio, 2)}, indent=2))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
