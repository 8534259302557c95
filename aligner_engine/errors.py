"""Typed errors raised by the engine.

Every message is one line that names the source (a file, a config field) and the problem, so
the CLI can print it as is and the service can store it as the job's failure reason.
"""

from __future__ import annotations


class AlignerError(Exception):
    """Base class of every error the engine raises on purpose."""


class AlignerInputError(AlignerError):
    """An input (model, curve, config or cell file) cannot be used.

    Parameters
    ----------
    source : str
        What was wrong: a file name, or a config field such as ``cell.cutter.diameter_mm``.
    problem : str
        One line saying what is wrong with it.
    """

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: {problem}")


class InputTooLargeError(AlignerInputError):
    """An input holds more points than the limit (``count`` > ``limit``), e.g. a trim line
    of a million points that would hold a worker for minutes."""

    def __init__(self, source: str, kind: str, count: int, limit: int) -> None:
        self.kind = kind
        self.count = count
        self.limit = limit
        super().__init__(source, f"{count} {kind} points, over the limit of {limit}")


class PathPlanningError(AlignerError):
    """A safe tool path cannot be planned (e.g. interference that no tilt within the cone clears).

    ``points`` lists the path indices (or other identifiers) that could not be made safe.
    """

    def __init__(self, problem: str, points: tuple[int, ...] = ()) -> None:
        self.problem = problem
        self.points = points
        suffix = f" (points {', '.join(map(str, points[:20]))}{'…' if len(points) > 20 else ''})"
        super().__init__(problem + (suffix if points else ""))


class RobotReachError(PathPlanningError):
    """The cell's arm cannot run the path for any tool rotation in one configuration.

    The message is one line naming the first target (program order) and axis, e.g.
    ``target 212: J4 203.1° beyond +200° for every tool rotation``; ``target`` is that index.
    """

    def __init__(self, problem: str, target: int) -> None:
        super().__init__(problem)
        self.target = target
