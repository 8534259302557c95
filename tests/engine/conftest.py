"""Engine fixtures: the real scans and generated cases, built once per session.

``make_dental_case(scan, **spec_fields)`` returns a cached :class:`DentalCase` for one scan (by
stem, e.g. ``"iosseg_001_upper"``) and a :class:`CaseSpec`; ``dental_cases`` is one clean case
per scan. Engine tests should take cases from here instead of building their own.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from aligner_engine.cases import CaseSpec, DentalCase, load_scan, make_case
from aligner_engine.io import DentalLabels, Model
from tests.conftest import scan_paths

SCAN_NAMES = [p.stem for p in scan_paths()]


@pytest.fixture(scope="session")
def dental_scans(dental_dir: Path) -> dict[str, tuple[Model, DentalLabels]]:
    """The 8 scans as (mesh, labels), keyed by file stem."""
    return {p.stem: load_scan(p) for p in scan_paths()}


@pytest.fixture(scope="session")
def make_dental_case(
    dental_scans: dict[str, tuple[Model, DentalLabels]],
) -> Callable[..., DentalCase]:
    """Factory ``(scan, **CaseSpec fields) -> DentalCase``, cached for the session."""
    cache: dict[tuple[str, tuple[tuple[str, Any], ...]], DentalCase] = {}

    def factory(scan: str, **spec_fields: Any) -> DentalCase:
        key = (scan, tuple(sorted(spec_fields.items())))
        if key not in cache:
            mesh, labels = dental_scans[scan]
            spec = CaseSpec(**spec_fields)
            cache[key] = make_case(mesh, labels, spec, name=f"{scan}-seed{spec.seed}")
        return cache[key]

    return factory


@pytest.fixture(scope="session")
def dental_cases(make_dental_case: Callable[..., DentalCase]) -> list[DentalCase]:
    """One clean case per scan (seed = the scan's index), in scan order."""
    return [make_dental_case(name, seed=i) for i, name in enumerate(SCAN_NAMES)]
