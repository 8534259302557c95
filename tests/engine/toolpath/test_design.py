"""The loop the cutter follows, fitted to the designed line (aligner_engine/toolpath/design.py)."""

from __future__ import annotations

import numpy as np
import pytest

from aligner_engine.toolpath.design import DesignConfig, fit_loop
from aligner_engine.toolpath.surface import Surface
from tests.engine.toolpath.synthetic import circle, plane_model


@pytest.mark.parametrize("radius_mm", [2.0, 3.0, 6.0])
def test_loop_steps_straddle_the_designed_line(radius_mm: float) -> None:
    """A 0.5 mm step of the loop on a circle lies inside it by its sagitta s = step² / 8r; the
    loop's points move out by s/2, so the loop runs from s/2 outside the smoothed line to s/2
    inside it, where it ran from on it to s inside, and the sent points are s/2 nearer."""
    surface = Surface(plane_model())
    sent = circle(radius_mm=radius_mm, n=4000)  # dense: some sent points lie mid-step
    on_line = fit_loop(surface, sent, DesignConfig(straddle_loop=False))
    straddled = fit_loop(surface, sent, DesignConfig())
    assert len(straddled.loop) == len(on_line.loop)
    step = 2 * np.pi * radius_mm / len(on_line.loop)
    sagitta = step**2 / (8 * radius_mm)
    # The smoothing (against export noise) shrinks a circle a little: by shrunk.
    smoothed = np.linalg.norm(on_line.loop[:, :2], axis=1)
    np.testing.assert_allclose(smoothed, smoothed.mean(), atol=0.05 * sagitta)
    shrunk = radius_mm - smoothed.mean()
    radii = np.linalg.norm(straddled.loop[:, :2], axis=1)
    np.testing.assert_allclose(radii, smoothed.mean() + sagitta / 2, atol=0.05 * sagitta)
    tol = 0.05 * sagitta
    assert np.nanmax(on_line.design_deviation_mm) == pytest.approx(shrunk + sagitta, abs=tol)
    assert np.nanmax(straddled.design_deviation_mm) == pytest.approx(shrunk + sagitta / 2, abs=tol)
