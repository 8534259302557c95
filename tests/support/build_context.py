"""The image's build context as Docker sees it: the checkout less what .dockerignore names (its
plain and ``**/`` patterns, the only kinds it uses)."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path

from tests.support.processes import REPO_ROOT


def dockerignore_patterns() -> list[str]:
    lines = (REPO_ROOT / ".dockerignore").read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith("#")]


def is_dockerignored(rel_path: str, patterns: list[str] | None = None) -> bool:
    """Whether the path (relative to the checkout, ``/``-separated) stays out of the context."""
    parts = Path(rel_path).parts
    for pattern in patterns if patterns is not None else dockerignore_patterns():
        if pattern.startswith("**/"):
            if any(fnmatch.fnmatch(part, pattern[3:]) for part in parts):
                return True
        elif any(fnmatch.fnmatch("/".join(parts[:n]), pattern) for n in range(1, len(parts) + 1)):
            return True
    return False


def copy_build_context(dest: Path) -> Path:
    patterns = dockerignore_patterns()

    def ignore(directory: str, names: list[str]) -> set[str]:
        rel = Path(directory).relative_to(REPO_ROOT)
        return {name for name in names if is_dockerignored((rel / name).as_posix(), patterns)}

    shutil.copytree(REPO_ROOT, dest, ignore=ignore)
    return dest
