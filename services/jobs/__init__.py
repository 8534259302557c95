"""The job domain: one state machine and everything that moves a job through it.

- ``states``: job and upload states, the transition table, ``ACTIVE``, ``allowed_actions``,
  ``may_reach_robot`` and :func:`states.transition` (every change is a ``job_events`` row).
- ``messages``: task names, queues and ``Dispatch`` (every message to the broker goes out
  through it, after the commit, with the job's priority).
- ``repository``: the job queries (one filter, one keyset pagination, one time parser).
- ``submission``: a new job from the MES.  ``actions``: the operator actions, one table.
- ``stages``: the compute worker's claim, lease and results.  ``transfers``: the robot
  upload marks.  ``sweep``: re-sends what the broker lost.

Each public function that changes a job commits its own transaction; callers never commit.
"""
