"""The pictures: valid PNGs, deterministic, showing what they should."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.image import imread

from aligner_engine.cell import CellProfile
from aligner_engine.plots import joints_png, registration_png, tool_frames_png, zlayers_png
from aligner_engine.search import LayerScore
from aligner_engine.toolpath import plan_toolpath
from tests.engine.toolpath.synthetic import circle, plane_model

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def decode(data: bytes) -> np.ndarray:
    assert data.startswith(PNG_MAGIC)
    return np.asarray(imread(io.BytesIO(data), format="png"))


def red_pixels(img: np.ndarray) -> int:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r > 0.8) & (g < 0.3) & (b < 0.3)).sum())


def test_registration_picture_shows_the_curve_and_is_deterministic() -> None:
    model = plane_model()
    data = registration_png(model, circle())
    img = decode(data)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert red_pixels(img) > 200  # the curve is drawn in red
    assert registration_png(model, circle()) == data
    assert registration_png(model, circle(radius_mm=8.0)) != data


def test_zlayer_plot_with_and_without_layers() -> None:
    layers = [
        LayerScore(dz, 0.01 + abs(dz) * 0.1, 0.05 + abs(dz) * 0.2, 12)
        for dz in np.linspace(-3, 3, 13)
    ]
    with_layers = decode(zlayers_png(layers))
    empty = decode(zlayers_png([]))
    assert with_layers.shape == empty.shape
    assert not np.array_equal(with_layers, empty)
    assert zlayers_png(layers) == zlayers_png(layers)


def test_tool_frames_picture_has_the_three_axis_colours() -> None:
    model = plane_model()
    path = plan_toolpath(model, circle(), CellProfile())
    img = decode(tool_frames_png(path, model))
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert red_pixels(img) > 50
    assert int(((g > 0.4) & (r < 0.3) & (b < 0.3)).sum()) > 50  # green y axes
    assert int(((b > 0.8) & (r < 0.3) & (g < 0.3)).sum()) > 50  # blue z axes


def test_joints_picture_shades_the_limits_and_draws_every_joint() -> None:
    t = np.linspace(0, 1, 120)
    joints = np.column_stack([60 * np.sin(2 * np.pi * (t + k / 6)) for k in range(6)])
    lower, upper = [-90.0] * 6, [90.0] * 6
    kinds = ["approach"] + ["cut"] * 118 + ["retract"]
    data = joints_png(joints, lower, upper, 10.0, kinds, "joints")
    img = decode(data)
    assert joints_png(joints, lower, upper, 10.0, kinds, "joints") == data
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert int(((r > 0.85) & (g < 0.8) & (b < 0.8)).sum()) > 1000  # the red bands
    assert int(((r < 0.3) & (g < 0.3) & (b < 0.3)).sum()) > 600  # six curves and frames
    beyond = joints.copy()
    beyond[50, 2] = 95.0  # past a limit: the picture changes
    assert joints_png(beyond, lower, upper, 10.0, kinds, "joints") != data


def test_registration_picture_with_the_fit_colours_by_deviation_and_marks_outliers() -> None:
    from aligner_engine.plots import _broken_closed

    curve = circle()
    curve[5::40, 2] += 3.0  # 10 outliers off the plane
    sent = np.roll(curve, -30, axis=0)[40:]  # and a missing stretch
    path = plan_toolpath(plane_model(), sent, CellProfile())
    fit = path.fit
    data = registration_png(plane_model(), sent, "fit", fit)
    img = decode(data)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert ((g > 0.45) & (r < 0.3) & (b < 0.3)).sum() > 100  # design within the tolerance: green
    assert ((b > 0.6) & (r < 0.3) & (g < 0.5)).sum() > 20  # the bridge in blue
    # the drawn line breaks at the missing stretch and never joins an outlier
    line = _broken_closed(sent, ~fit.outliers, 6.0)
    assert np.isnan(line[:, 0]).sum() == 1
    drawn = line[np.isfinite(line[:, 0])]
    assert not any(np.all(np.isclose(drawn, o), axis=1).any() for o in sent[fit.outliers])
    assert tool_frames_png(path, plane_model()) == tool_frames_png(path, plane_model())


def test_png_writer_is_lossless_and_carries_no_metadata() -> None:
    import struct

    from PIL import Image

    from aligner_engine.plots import png_bytes

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    rgb[10:20] = 255  # runs, as on a white page
    data = png_bytes(rgb)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")), rgb)
    assert png_bytes(rgb.copy()) == data
    chunks, at = [], len(PNG_MAGIC)
    while at < len(data):
        (length,) = struct.unpack(">I", data[at : at + 4])
        chunks.append(data[at + 4 : at + 8])
        at += 12 + length
    assert chunks == [b"IHDR", b"IDAT", b"IEND"]  # no time, text or software chunks


def test_a_models_pictures_share_one_read_only_sample_of_it() -> None:
    from aligner_engine.plots import _model_sample

    model = plane_model()
    points, normals = _model_sample(model)
    assert _model_sample(model)[0] is points
    assert len(points) == len(model.points) + len(model.triangles)  # vertices and centroids
    assert normals is not None and not points.flags.writeable and not normals.flags.writeable
    assert _model_sample(plane_model())[0] is not points  # another model, its own sample


def test_the_same_bytes_whether_a_models_views_are_remembered_or_not() -> None:
    from aligner_engine import plots

    model = plane_model()
    path = plan_toolpath(model, circle(), CellProfile())
    first = registration_png(model, circle(), "fit", path.fit)  # builds the views
    assert len(plots._VIEWS(model)) == 2  # top and oblique, kept with the model
    again = registration_png(model, circle(), "fit", path.fit)
    plots._VIEWS.clear()
    plots._model_sample.clear()
    assert again == first == registration_png(model, circle(), "fit", path.fit)
