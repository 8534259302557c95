"""Pictures a person would rather look at than read, as PNG bytes.

- ``registration_png``: the registered trim line on the model (top and oblique views).
- ``zlayers_png``: the paper's Fig. 12, mean and max distance per z layer of the search.
- ``tool_frames_png``: the paper's Fig. 21, tool frames along the path (red x, green y, blue z).
- ``joints_png``: the arm's six joints along the program with their limits shaded.

With the path's fit to the design, the line is coloured by its deviation from the design
(green within the tolerance, to red at twice it), dropped outliers are black crosses (never
joined into the line), a bridged stretch is blue, and a missing stretch is never drawn as a
chord.

Drawn with Pillow on numpy rasters: views of 3D data are orthographic projections, the model a
grey raster of its points. matplotlib drew these before: its import (~0.5 s) and its per-artist
drawing (0.1-0.3 s a picture) were most of a job's picture time. Lines and text are drawn at
twice the size and reduced (antialiasing); the model raster, smooth anyway, is stretched at the
final size and only doubled. The PNG is written here: every row "up"-filtered (Pillow's encoder
tries all five filters per row, most of its time) and deflated by ISA-L (about 8 times zlib
level 1's speed for the same size), no metadata. The same input gives the same bytes.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from isal import isal_zlib
from PIL import Image, ImageDraw, ImageFont

from aligner_engine.io import Model
from aligner_engine.memo import PerObject
from aligner_engine.search import LayerScore
from aligner_engine.toolpath.design import LoopFit
from aligner_engine.toolpath.planner import ToolPath

_MAX_MODEL_POINTS = 200_000
_SCALE = 2  # supersampling factor
_MODEL_GREY = 0.55  # darkest grey of the model raster (0 black, 1 white)
_GRID = (225, 225, 225)
_MEAN_COLOUR = (31, 119, 180)
_MAX_COLOUR = (255, 127, 14)

RGB = tuple[int, int, int]
# Deviation from the design, 0 .. 2 x tolerance: ColorBrewer RdYlGn, reversed.
_DEVIATION_STOPS: tuple[RGB, ...] = (
    (26, 150, 65), (166, 217, 106), (255, 255, 191), (253, 174, 97), (215, 25, 28),
)  # fmt: skip
_BRIDGE_COLOUR: RGB = (31, 95, 214)
_GAP_BREAK_MM = 6.0
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_DEFLATE_LEVEL = 1  # ISA-L's 0..3: 2 and 3 are no smaller on these pictures


def _deviation_colours(fraction: np.ndarray) -> list[RGB]:
    """Colours of deviations given as fractions (n,) of twice the tolerance (clipped)."""
    stops = np.array(_DEVIATION_STOPS, dtype=np.float64)
    x = np.clip(np.nan_to_num(fraction), 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(x.astype(np.int64), len(stops) - 2)
    f = (x - i)[:, None]
    rgb = np.rint(stops[i] * (1 - f) + stops[i + 1] * f).astype(int)
    return [(int(r), int(g), int(b)) for r, g, b in rgb]


def _broken_closed(points: np.ndarray, keep: np.ndarray, gap_mm: float) -> np.ndarray:
    """The kept points (k, 3) as a closed polyline with NaN rows where two consecutive kept
    points are farther apart than gap_mm (a missing stretch is not a chord)."""
    kept = points[keep]
    closed = np.vstack([kept, kept[:1]])
    jump = np.linalg.norm(np.diff(closed, axis=0), axis=1) > gap_mm
    out = []
    for i in range(len(kept)):
        out.append(closed[i])
        if jump[i]:
            out.append(np.full(points.shape[1], np.nan))
    out.append(closed[-1])
    return np.asarray(out)


@lru_cache(maxsize=8)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size * _SCALE)


_MEASURE = ImageDraw.Draw(Image.new("L", (1, 1)))


@lru_cache(maxsize=1024)
def _label(
    text: str, size: int, anchor: str, vertical: bool = False
) -> tuple[Image.Image, int, int]:
    """The text as a mask (white on black) at the final size and its offset from the anchor
    point (final px), rendered once at _SCALE and reduced (antialiased as the lines are):
    tick labels and legends repeat in every picture of every job. ``vertical``: turned a
    quarter left (no offset: the caller centres it)."""
    font = _font(size)
    anchor = "lt" if vertical else anchor
    left, top, right, bottom = (int(v) for v in _MEASURE.textbbox((0, 0), text, font, anchor))
    # Whole final pixels on each side, so the reduction keeps the anchor where it was.
    left, top = _SCALE * math.floor(left / _SCALE), _SCALE * math.floor(top / _SCALE)
    right, bottom = _SCALE * math.ceil(right / _SCALE), _SCALE * math.ceil(bottom / _SCALE)
    mask = Image.new("L", (max(_SCALE, right - left), max(_SCALE, bottom - top)), 0)
    ImageDraw.Draw(mask).text((-left, -top), text, fill=255, font=font, anchor=anchor)
    if vertical:
        mask = mask.rotate(90, expand=True)
    return mask.reduce(_SCALE), left // _SCALE, top // _SCALE


def png_bytes(rgb: np.ndarray) -> bytes:
    """A PNG of an RGB raster (h, w, 3) uint8: every row "up"-filtered, one zlib stream."""
    h, w, _ = rgb.shape
    rows = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(h, w * 3)
    raw = np.empty((h, w * 3 + 1), dtype=np.uint8)
    raw[:, 0] = 2  # filter type "up": the difference to the row above (none above the first)
    raw[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=raw[1:, 1:])

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8 bits, RGB, no interlace
    idat = isal_zlib.compress(raw.tobytes(), _DEFLATE_LEVEL)
    return _PNG_MAGIC + chunk(b"IHDR", header) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def warm_up() -> None:
    """Load the fonts and the PNG encoder once (a long-lived process calls it at start)."""
    for size in (10, 11, 12, 13, 14):
        _font(size)
    zlayers_png([])


_Box = tuple[float, float, float, float]
_InkOp = Callable[[ImageDraw.ImageDraw, np.ndarray], None]


# Ink drawn this far apart (the area between, final px) is doubled and reduced in two regions:
# about what a region's own overhead costs to double and reduce.
_INK_APART_PX = 40_000


def _area(box: _Box) -> float:
    return (box[2] - box[0]) * (box[3] - box[1])


def _overlap(a: _Box, b: _Box) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


class _Canvas:
    """A white picture of width x height pixels. Areas, frames, text and the model raster are
    drawn at that size (nothing to antialias, or antialiased already); lines and dots ("ink")
    at _SCALE times it, over a copy of the picture under their bounding box only, and reduced
    back into it (antialiasing where it matters: a fraction of the picture, and no picture-size
    raster at twice the size). The ink is kept until something drawn at the final size would
    touch it, so what is drawn later still lies on top of it."""

    def __init__(self, width: int, height: int) -> None:
        self.size = (width, height)
        self.image = Image.new("RGB", (width, height), "white")
        self.draw = ImageDraw.Draw(self.image)
        self._ink: list[_InkOp] = []
        self._ink_box: _Box | None = None  # final px

    def _add_ink(self, xy: np.ndarray, reach: float, op: _InkOp) -> None:
        """op draws at _SCALE on a region given its origin (2,) in scaled px; it stays within
        ``reach`` (final px) of the points xy (n, 2) (final px)."""
        box = (
            float(xy[:, 0].min()) - reach,
            float(xy[:, 1].min()) - reach,
            float(xy[:, 0].max()) + reach,
            float(xy[:, 1].max()) + reach,
        )
        pending = self._ink_box
        if pending is not None:
            union = (
                min(box[0], pending[0]),
                min(box[1], pending[1]),
                max(box[2], pending[2]),
                max(box[3], pending[3]),
            )
            apart = _area(union) - _area(box) - _area(pending)
            if apart > 0.5 * (_area(box) + _area(pending)) and apart > _INK_APART_PX:
                self.flush()  # far apart (another panel): two small regions, not one large
            else:
                box = union
        self._ink_box = box
        self._ink.append(op)

    def _flat(self, box: _Box) -> None:
        """Before drawing at the final size within box: the ink it would cover goes first."""
        if self._ink_box is not None and _overlap(box, self._ink_box):
            self.flush()

    def flush(self) -> None:
        """Draw the pending ink: the picture under it doubled, the ink drawn, reduced back."""
        if self._ink_box is None:
            return
        w, h = self.size
        x0, y0 = max(0, math.floor(self._ink_box[0])), max(0, math.floor(self._ink_box[1]))
        x1, y1 = min(w, math.ceil(self._ink_box[2]) + 1), min(h, math.ceil(self._ink_box[3]) + 1)
        ops, self._ink, self._ink_box = self._ink, [], None
        if x1 <= x0 or y1 <= y0:
            return
        region = self.image.crop((x0, y0, x1, y1))
        region = region.resize(
            (region.width * _SCALE, region.height * _SCALE), Image.Resampling.NEAREST
        )
        draw = ImageDraw.Draw(region)
        origin = np.array([x0 * _SCALE, y0 * _SCALE], dtype=np.float64)
        for op in ops:
            op(draw, origin)
        self.image.paste(region.reduce(_SCALE), (x0, y0))

    def text(
        self,
        xy: tuple[float, float],
        text: str,
        size: int = 12,
        anchor: str = "la",
        fill: RGB = (0, 0, 0),
        vertical: bool = False,
    ) -> None:
        """Text at xy (final pixels); anchor as Pillow's (e.g. "mm" centred). ``vertical``
        turns it a quarter left (reads upwards), centred on xy."""
        mask, dx, dy = _label(text, size, anchor, vertical)
        if vertical:
            dx, dy = -mask.width // 2, -mask.height // 2
        x, y = round(xy[0]) + dx, round(xy[1]) + dy
        self._flat((x, y, x + mask.width, y + mask.height))
        self.draw.bitmap((x, y), mask, fill=fill)

    def lines(self, xy: np.ndarray, fill: RGB, width: float = 1.0) -> None:
        """A polyline through xy (n, 2) in final pixels."""
        if len(xy) < 2:
            return
        pts = np.asarray(xy, dtype=np.float64)
        w = max(1, round(width * _SCALE))

        def op(draw: ImageDraw.ImageDraw, origin: np.ndarray) -> None:
            flat = (pts * _SCALE - origin).ravel().tolist()
            draw.line(flat, fill=fill, width=w, joint="curve")

        self._add_ink(pts, w / _SCALE + 1, op)

    def broken_lines(self, xy: np.ndarray, fill: RGB, width: float = 1.0) -> None:
        """A polyline through xy (n, 2) broken at its NaN rows."""
        finite = np.isfinite(xy).all(axis=1)
        edges = np.flatnonzero(np.diff(np.r_[0, finite.astype(int), 0]))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            self.lines(xy[start:stop], fill, width)

    def dots(self, xy: np.ndarray, fills: Sequence[RGB], radius: float) -> None:
        if len(xy) == 0:
            return
        pts, colours, r = np.asarray(xy, dtype=np.float64), list(fills), radius * _SCALE

        def op(draw: ImageDraw.ImageDraw, origin: np.ndarray) -> None:
            for (x, y), fill in zip((pts * _SCALE - origin).tolist(), colours, strict=True):
                draw.ellipse((x - r, y - r, x + r, y + r), fill=fill)

        self._add_ink(pts, radius + 1, op)

    def crosses(self, xy: np.ndarray, fill: RGB, radius: float) -> None:
        d = np.array([[radius, radius], [radius, -radius]])
        pts = np.asarray(xy, dtype=np.float64)
        if len(pts):
            starts = np.concatenate([pts - d[0], pts - d[1]])
            self.segments(starts, np.concatenate([pts + d[0], pts + d[1]]), fill, 1.2)

    def segments(self, starts: np.ndarray, ends: np.ndarray, fill: RGB, width: float) -> None:
        if len(starts) == 0:
            return
        w = max(1, round(width * _SCALE))
        a, b = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)

        def op(draw: ImageDraw.ImageDraw, origin: np.ndarray) -> None:
            ends_px = np.hstack([a * _SCALE - origin, b * _SCALE - origin]).tolist()
            for x0, y0, x1, y1 in ends_px:
                draw.line([(x0, y0), (x1, y1)], fill=fill, width=w)

        self._add_ink(np.vstack([a, b]), w / _SCALE + 1, op)

    def markers(self, xy: np.ndarray, fill: RGB, shape: str, radius: float = 3.0) -> None:
        if len(xy) == 0:
            return
        pts, r = np.asarray(xy, dtype=np.float64), radius * _SCALE

        def op(draw: ImageDraw.ImageDraw, origin: np.ndarray) -> None:
            for x, y in (pts * _SCALE - origin).tolist():
                box = (x - r, y - r, x + r, y + r)
                if shape == "o":
                    draw.ellipse(box, fill=fill)
                else:
                    draw.rectangle(box, fill=fill)

        self._add_ink(pts, radius + 1, op)

    def fill(self, box: _Box, colour: RGB) -> None:
        if box[3] > box[1]:
            self._flat(box)
            self.draw.rectangle(box, fill=colour)

    def rectangle(self, box: _Box, outline: RGB) -> None:
        self._flat((box[0] - 1, box[1] - 1, box[2] + 1, box[3] + 1))
        self.draw.rectangle(box, outline=outline, width=1)

    def paste(self, tile: Image.Image, box: _Box) -> None:
        """A tile (see :func:`_tile`) at box's top left corner (final px)."""
        x0, y0 = round(box[0]), round(box[1])
        self._flat((x0, y0, x0 + tile.width, y0 + tile.height))
        self.image.paste(tile, (x0, y0))

    def png(self) -> bytes:
        self.flush()
        return png_bytes(np.asarray(self.image))


@dataclass(frozen=True)
class _Panel:
    """A data box (x0, x1, y0, y1) shown in a pixel box (left, top, right, bottom)."""

    data: tuple[float, float, float, float]
    pixels: tuple[float, float, float, float]

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        x0, x1, y0, y1 = self.data
        left, top, right, bottom = self.pixels
        px = left + (xy[:, 0] - x0) / (x1 - x0) * (right - left)
        py = bottom - (xy[:, 1] - y0) / (y1 - y0) * (bottom - top)
        return np.column_stack([px, py])

    @property
    def mm_per_px(self) -> float:
        return (self.data[1] - self.data[0]) / (self.pixels[2] - self.pixels[0])


def _equal_panel(
    xy: np.ndarray, pixels: tuple[float, float, float, float], pad: float = 0.04
) -> _Panel:
    """The panel showing all of xy (n, 2) at one scale on both axes, centred."""
    # Per column: numpy's min(axis=0) over two columns is ~20 times slower.
    lo = np.array([xy[:, 0].min(), xy[:, 1].min()])
    hi = np.array([xy[:, 0].max(), xy[:, 1].max()])
    left, top, right, bottom = pixels
    w, h = right - left, bottom - top
    per_px = max((hi - lo)[0] / w, (hi - lo)[1] / h, 1e-9) * (1 + 2 * pad)
    cx, cy = (lo + hi) / 2
    return _Panel(
        (cx - w / 2 * per_px, cx + w / 2 * per_px, cy - h / 2 * per_px, cy + h / 2 * per_px), pixels
    )


_Sample = tuple[np.ndarray, np.ndarray | None]


def _sample_of(model: Model) -> _Sample:
    """Points (k, 3) to draw the model with and their unit normals (or None): a cloud's
    points (strided down to _MAX_MODEL_POINTS), a mesh's vertices and face centroids. Read
    only (shared by the pictures of one model)."""
    points = np.asarray(model.points, dtype=np.float64)
    normals = None if model.normals is None else np.asarray(model.normals, dtype=np.float64)
    if model.triangles is not None:
        a, b, c = np.asarray(model.triangles).T  # three gathers: several times mean(axis=1)'s speed
        points = np.vstack([points, (points[a] + points[b] + points[c]) / 3.0])
        if normals is not None:
            normals = np.vstack([normals, (normals[a] + normals[b] + normals[c]) / 3.0])
    step = max(1, len(points) // _MAX_MODEL_POINTS)
    sample = points[::step], None if normals is None else normals[::step]
    for array in sample:
        if array is not None:
            array.setflags(write=False)
    return sample


# A job draws its model in up to three pictures over its two stages.
_model_sample: PerObject[Model, _Sample] = PerObject(_sample_of)


def _view_frame(curve: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and rotation (3, 3) (rows u, v, w) of the curve's principal axes, w the normal of
    the arch plane with the model's +y (occlusal in the scans) side up, so "top" looks down
    on the arch whatever the machining frame."""
    centre = curve.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((curve - centre).T))
    R = vecs[:, ::-1].T.copy()
    if R[2] @ np.array([0.0, 1.0, 0.0]) < 0:
        R[2] = -R[2]
    if np.linalg.det(R) < 0:
        R[1] = -R[1]
    return centre, R


def _screen(elev_deg: float, azim_deg: float) -> np.ndarray:
    """Rows (2, 3): the screen's right and up directions of an orthographic camera at
    elevation/azimuth (elev 90, azim -90 looks down z with x to the right and y up)."""
    e, a = math.radians(elev_deg), math.radians(azim_deg)
    right = [-math.sin(a), math.cos(a), 0.0]
    up = [-math.sin(e) * math.cos(a), -math.sin(e) * math.sin(a), math.cos(e)]
    return np.array([right, up])


@dataclass(frozen=True)
class _ModelView:
    """A model's sample seen along a projection: xy (n, 2), facing (n,) = |normal . view
    direction| (or None), its extents lo, hi (2,), and its rasters by panel."""

    xy: np.ndarray
    facing: np.ndarray | None
    lo: np.ndarray
    hi: np.ndarray
    rasters: dict[tuple[tuple[float, ...], tuple[float, ...]], Image.Image]


# A job's two registration pictures (the registration's, then the one coloured by the path's
# fit) see its model from the same views unless the fit drops outliers: one projection and
# raster each, in a process that runs both stages.
_VIEWS: PerObject[Model, dict[bytes, _ModelView]] = PerObject(lambda _: {})


def _model_view(model: Model, M: np.ndarray, origin: np.ndarray) -> _ModelView:
    """The model's sample projected by M (2, 3) (screen rows, model frame) about origin (3,)."""
    views = _VIEWS(model)
    key = np.asarray(M, dtype=np.float64).tobytes() + np.asarray(origin, np.float64).tobytes()
    view = views.get(key)
    if view is None:
        sample, normals = _model_sample(model)
        xy = (sample - origin) @ M.T
        facing = None if normals is None else np.abs(normals @ np.cross(M[0], M[1]))
        lo = np.array([xy[:, 0].min(), xy[:, 1].min()])  # per column: ~20x min(axis=0)'s speed
        hi = np.array([xy[:, 0].max(), xy[:, 1].max()])
        for array in (xy, facing):
            if array is not None:
                array.setflags(write=False)
        view = _ModelView(xy, facing, lo, hi, {})
        if len(views) >= 8:  # a few views a model
            views.clear()
        views[key] = view
    return view


def _draw_model(canvas: _Canvas, panel: _Panel, view: _ModelView) -> None:
    """The model raster of view in panel."""
    key = (panel.data, panel.pixels)
    raster = view.rasters.get(key)
    if raster is None:
        raster = _raster(panel, view.xy, view.facing)
        if len(view.rasters) >= 4:
            view.rasters.clear()
        view.rasters[key] = raster
    canvas.paste(raster, panel.pixels)


def _raster(panel: _Panel, xy: np.ndarray, facing: np.ndarray | None) -> Image.Image:
    """The model's points (n, 2, in panel data units) as a grey raster: each cell shaded by
    how much its surface faces the viewer (``facing`` (n,) = |normal . view direction|, or
    by point density without normals). Cells are sized to the point count so a sparse mesh
    still reads as a surface. Stretched over the panel (final px), bilinear."""
    left, top, right, bottom = panel.pixels
    cells_x = int(np.clip(0.9 * math.sqrt(len(xy)), 60, (right - left) / 1.5))
    cells_y = max(1, round(cells_x * (bottom - top) / (right - left)))
    px = panel.to_px(xy)
    i = ((px[:, 0] - left) / (right - left) * cells_x).astype(np.int64)
    j = ((px[:, 1] - top) / (bottom - top) * cells_y).astype(np.int64)
    inside = (i >= 0) & (i < cells_x) & (j >= 0) & (j < cells_y)
    cell = j[inside] * cells_x + i[inside]
    counts = np.bincount(cell, minlength=cells_x * cells_y).astype(np.float64)
    if facing is None:
        typical = float(np.median(counts[counts > 0])) if counts.any() else 1.0
        dark = 1.0 - np.exp(-counts / typical)
    else:  # Lambert-like: faces towards the viewer light, edge-on dark
        lit = np.bincount(cell, weights=facing[inside], minlength=len(counts))
        dark = np.where(counts > 0, 1.0 - 0.6 * lit / np.maximum(counts, 1.0), 0.0)
    dark, covered = dark.reshape(cells_y, cells_x), (counts > 0).reshape(cells_y, cells_x)
    # An empty cell inside the surface (3 or 4 of its 4 neighbours covered) takes their mean.
    pad_dark, pad_cov = np.pad(dark, 1), np.pad(covered, 1).astype(np.float64)
    near = [(slice(1, -1), slice(2, None)), (slice(1, -1), slice(None, -2))]
    near += [(slice(2, None), slice(1, -1)), (slice(None, -2), slice(1, -1))]
    n_cov = sum(pad_cov[k] for k in near)
    fill = ~covered & (n_cov >= 3)
    dark = np.where(fill, sum(pad_dark[k] for k in near) / np.maximum(n_cov, 1), dark)
    grey = np.clip((1.0 - _MODEL_GREY * dark) * 255, 0, 255).astype(np.uint8)
    x0, y0, x1, y1 = (round(v) for v in panel.pixels)
    return Image.fromarray(grey, mode="L").resize((x1 - x0, y1 - y0), Image.Resampling.BILINEAR)


def _scale_bar(canvas: _Canvas, panel: _Panel) -> None:
    """A 10 mm bar in the lower left corner of the panel."""
    left, _, _, bottom = panel.pixels
    length = 10.0 / panel.mm_per_px
    y = bottom - 12
    canvas.lines(np.array([[left + 12, y], [left + 12 + length, y]]), (0, 0, 0), 2)
    canvas.text((left + 12 + length / 2, y - 4), "10 mm", size=10, anchor="md")


def registration_png(
    model: Model,
    registered_curve: np.ndarray,
    title: str = "",
    fit: LoopFit | None = None,
    tolerance_mm: float = 0.3,
) -> bytes:
    """Model points (grey) and the registered curve (red) seen from two sides.

    registered_curve : (n, 3) float64 in the model frame. With ``fit`` (the path's fit to this
    curve) the curve is coloured by its deviation from the cut, outliers are crosses and the
    bridged loop stretches blue. The views are along the curve's principal axes u, v, w (w
    across the arch plane): from the top, and oblique.
    """
    curve = np.asarray(registered_curve, dtype=np.float64)
    centre, R = _view_frame(curve if fit is None else curve[~fit.outliers])
    view_curve = (curve - centre) @ R.T
    closed = np.vstack([view_curve, view_curve[:1]])
    canvas = _Canvas(1210, 572)
    canvas.text((605, 14), title or f"registered trim line on {model.name}", 14, "mt")
    views = ((90.0, -90.0, "top (u right, v up)"), (15.0, -60.0, "oblique (elev 15°, azim -60°)"))
    for k, (elev, azim, label) in enumerate(views):
        S = _screen(elev, azim)
        view = _model_view(model, S @ R, centre)
        box = (20 + 600 * k, 62, 590 + 600 * k, 560)
        panel = _equal_panel(np.vstack([view.lo, view.hi, closed @ S.T]), box)
        _draw_model(canvas, panel, view)
        if fit is None:
            canvas.lines(panel.to_px(closed @ S.T), (255, 0, 0), 1.6)
        else:
            _draw_fit(canvas, panel, view_curve @ S.T, fit, ((fit.loop - centre) @ R.T) @ S.T,
                      tolerance_mm)  # fmt: skip
        canvas.rectangle(box, (160, 160, 160))
        canvas.text(((box[0] + box[2]) / 2, 54), label, 12, "md")
        _scale_bar(canvas, panel)
    if fit is not None:  # the colour scale
        # Below the title, its labels beside it: clear of a long title and the panel's label.
        x0, x1, y = 975.0, 1150.0, 32.0
        colours = _deviation_colours(np.linspace(0, 1, 64))
        for i, colour in enumerate(colours):
            a = x0 + (x1 - x0) * i / 64
            canvas.fill((a, y, a + (x1 - x0) / 64 + 0.5, y + 8), colour)
        canvas.text((x0 - 3, y + 4), "0", 9, "rm")
        canvas.text((x1 + 3, y + 4), f"{2 * tolerance_mm:g} mm", 9, "lm")
        canvas.text((x0 - 14, y + 4), "deviation from the cut", 9, "rm")
    return canvas.png()


def _draw_fit(
    canvas: _Canvas,
    panel: _Panel,
    curve_xy: np.ndarray,
    fit: LoopFit,
    loop_xy: np.ndarray,
    tolerance_mm: float,
) -> None:
    """The design coloured by deviation, outliers as crosses, the bridged loop stretches."""
    keep = ~fit.outliers
    canvas.broken_lines(panel.to_px(_broken_closed(curve_xy, keep, _GAP_BREAK_MM)), (51,) * 3, 0.6)
    colours = _deviation_colours(fit.design_deviation_mm[keep] / (2 * tolerance_mm))
    canvas.dots(panel.to_px(curve_xy[keep]), colours, 1.6)
    if fit.outliers.any():
        canvas.crosses(panel.to_px(curve_xy[fit.outliers]), (0, 0, 0), 3.0)
    bridged = np.where(fit.loop_bridged[:, None], loop_xy, np.nan)
    canvas.broken_lines(panel.to_px(bridged), _BRIDGE_COLOUR, 2.0)


def _nice_ticks(lo: float, hi: float, count: int = 7) -> np.ndarray:
    """Round-numbered ticks (1, 2 or 5 times a power of ten apart) covering lo..hi."""
    raw = (hi - lo) / max(count - 1, 1)
    power = 10.0 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    return np.arange(math.ceil(lo / step) * step, hi + 1e-9 * step, step)


def _log_ticks(lo: float, hi: float) -> np.ndarray:
    """Ticks at 1, 2 and 5 times powers of ten within lo..hi (decades only over a wide range)."""
    first, last = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    mantissas = (1.0,) if last - first > 4 else (1.0, 2.0, 5.0)
    ticks = [m * 10.0**e for e in range(first, last + 1) for m in mantissas]
    return np.array([t for t in ticks if lo <= t <= hi])


def zlayers_png(layers: Sequence[LayerScore], title: str = "") -> bytes:
    """Mean and max distance (mm, log scale) against the z offset of each layer (paper Fig. 12).

    With no layers the figure says so (callers give the robust method's z profile instead).
    """
    canvas = _Canvas(770, 462)
    pixels = (78.0, 40.0, 750.0, 400.0)
    left, top, right, bottom = pixels
    canvas.text((414, 14), title or "z-layer scores", 13, "mt")
    canvas.text((414, 448), "z-layer offset dz (mm)", 12, "md")
    canvas.text((18, 220), "distance (mm)", 12, vertical=True)
    if not layers:
        canvas.rectangle(pixels, (0, 0, 0))
        canvas.text(((left + right) / 2, (top + bottom) / 2), "no z layers", 14, "mm")
        return canvas.png()
    dz = np.array([x.dz_mm for x in layers], dtype=np.float64)
    order = np.argsort(dz, kind="stable")
    dz = dz[order]
    mean = np.array([x.mean_mm for x in layers], dtype=np.float64)[order]
    mx = np.array([x.max_mm for x in layers], dtype=np.float64)[order]
    values = np.r_[mean, mx]
    positive = values[values > 0]
    lo = float(positive.min()) if len(positive) else 1e-3
    hi = max(float(values.max()), lo * 10)
    log_lo, log_hi = (
        math.log10(lo) - 0.05 * math.log10(hi / lo),
        math.log10(hi) + 0.05 * math.log10(hi / lo),
    )
    span = max(float(dz[-1] - dz[0]), 1e-6)
    x_lo, x_hi = float(dz[0]) - 0.03 * span, float(dz[-1]) + 0.03 * span
    panel = _Panel((x_lo, x_hi, log_lo, log_hi), pixels)

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return panel.to_px(np.column_stack([x, np.log10(np.maximum(y, 10.0**log_lo))]))

    for t in _nice_ticks(x_lo, x_hi):
        ((px, _),) = panel.to_px(np.array([[t, log_lo]]))
        canvas.lines(np.array([[px, top], [px, bottom]]), _GRID, 1)
        canvas.lines(np.array([[px, bottom], [px, bottom + 5]]), (0, 0, 0), 1)
        canvas.text((px, bottom + 8), f"{t:g}", 11, "mt")
    for t in _log_ticks(10.0**log_lo, 10.0**log_hi):
        ((_, py),) = panel.to_px(np.array([[x_lo, math.log10(t)]]))
        canvas.lines(np.array([[left, py], [right, py]]), _GRID, 1)
        canvas.lines(np.array([[left - 5, py], [left, py]]), (0, 0, 0), 1)
        canvas.text((left - 8, py), f"{t:g}", 11, "rm")
    best = float(dz[int(np.argmin(mean))])
    ((bx, _),) = panel.to_px(np.array([[best, log_lo]]))
    for y0 in np.arange(top, bottom, 10.0):  # dashed
        canvas.lines(np.array([[bx, y0], [bx, min(y0 + 5, bottom)]]), (128, 128, 128), 1)
    for series, colour, shape in ((mean, _MEAN_COLOUR, "o"), (mx, _MAX_COLOUR, "s")):
        xy = to_px(dz, series)
        canvas.lines(xy, colour, 1.5)
        canvas.markers(xy, colour, shape, 3.0 if len(xy) <= 80 else 1.5)
    canvas.rectangle(pixels, (0, 0, 0))
    legend = (right - 150, bottom - 56, right - 10, bottom - 10)  # V-shaped data: free corner
    canvas.rectangle(legend, (200, 200, 200))
    for k, (label, colour, shape) in enumerate(
        (("mean distance", _MEAN_COLOUR, "o"), ("max distance", _MAX_COLOUR, "s"))
    ):
        y = legend[1] + 12 + 22 * k
        canvas.lines(np.array([[legend[0] + 8, y], [legend[0] + 32, y]]), colour, 1.5)
        canvas.markers(np.array([[legend[0] + 20, y]]), colour, shape)
        canvas.text((legend[0] + 40, y), label, 11, "lm")
    return canvas.png()


def tool_frames_png(toolpath: ToolPath, model: Model | None = None, n_frames: int = 60) -> bytes:
    """The loop with TCP frames drawn every few points: x red, y green, z blue (paper Fig. 21).

    Arrows are 3 mm long; the tool axis out of the surface is -z. Seen obliquely in the loop's
    principal axes u, v, w (w across the arch plane).
    """
    centre, Rv = _view_frame(toolpath.loop_points)
    S = _screen(35.0, -60.0) @ Rv  # model frame -> screen
    loop = (np.vstack([toolpath.loop_points, toolpath.loop_points[:1]]) - centre) @ S.T
    canvas = _Canvas(880, 715)
    s = toolpath.summary
    canvas.text(
        (440, 14),
        f"tool frames: {len(toolpath)} targets, max tilt {s['max_tilt_deg']:.1f}°, "
        f"max {s['max_deg_per_mm']:.1f}°/mm",
        13,
        "mt",
    )
    box = (20.0, 40.0, 860.0, 680.0)
    panel = _equal_panel(loop, box, pad=0.1)
    if model is not None:
        _draw_model(canvas, panel, _model_view(model, S, centre))
    canvas.lines(panel.to_px(loop), (0, 0, 0), 1.0)
    cut = np.array([k for k, kind in enumerate(toolpath.kinds) if kind == "cut"], dtype=np.int64)
    pick = cut[:: max(1, len(cut) // n_frames)]
    q = toolpath.quaternions[pick]
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    # Rotation matrix columns from [w, x, y, z].
    cols = (
        np.column_stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)]),
        np.column_stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)]),
        np.column_stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]),
    )
    p = (toolpath.positions[pick] - centre) @ S.T
    for col, colour in zip(cols, ((255, 0, 0), (0, 160, 0), (0, 0, 255)), strict=True):
        canvas.segments(panel.to_px(p), panel.to_px(p + 3.0 * (col @ S.T)), colour, 2.0)
    canvas.rectangle(box, (160, 160, 160))
    canvas.text(
        (440, 700), "oblique view (elev 35°, azim -60°) in the loop's principal axes", 11, "md"
    )
    _scale_bar(canvas, panel)
    return canvas.png()


def joints_png(
    joints_deg: np.ndarray,
    lower_deg: Sequence[float],
    upper_deg: Sequence[float],
    margin_deg: float,
    kinds: Sequence[str],
    title: str = "",
) -> bytes:
    """The six joints along the program (one panel each, target index on x), the range beyond
    the limits shaded red and the margin inside them amber: "can the arm do it" at a glance.

    joints_deg : (k, 6) in program order; kinds : the role of each target (the cut is drawn
    solid, approach / retract moves dashed).
    """
    q = np.asarray(joints_deg, dtype=np.float64)
    t = np.arange(len(q), dtype=np.float64)
    cut = np.array([kd not in ("approach", "retract") for kd in kinds], dtype=bool)
    canvas = _Canvas(990, 935)
    canvas.text((495, 12), title or "joints along the program", 11, "mt")
    left, right, top, height, gap = 86.0, 880.0, 36.0, 136.0, 10.0
    x_hi = max(float(len(q) - 1), 1.0)
    for j in range(6):
        lo, hi = float(lower_deg[j]), float(upper_deg[j])
        # The whole range, a little beyond the limits, so the distance to them is visible.
        pad = 0.08 * (hi - lo)
        y0, y1 = lo - pad, hi + pad
        box = (left, top + j * (height + gap), right, top + j * (height + gap) + height)
        panel = _Panel((0.0, x_hi, y0, y1), box)
        for band_lo, band_hi, colour in (
            (y0, lo, (240, 194, 194)),
            (hi, y1, (240, 194, 194)),
            (lo, lo + margin_deg, (251, 224, 196)),
            (hi - margin_deg, hi, (251, 224, 196)),
        ):
            (_, ya), (_, yb) = panel.to_px(np.array([[0.0, band_hi], [0.0, band_lo]]))
            canvas.fill((left, max(ya, box[1]), right, min(yb, box[3])), colour)
        xy = panel.to_px(np.column_stack([t, q[:, j]]))
        for run in _runs(cut):  # the cut solid, approach and retract dashed
            if cut[run[0]]:
                canvas.lines(xy[run[0] : run[1] + 1], (0, 0, 0), 1.0)
            else:
                for k in range(run[0], run[1], 2):
                    canvas.lines(xy[k : min(k + 2, run[1] + 1)], (0, 0, 0), 1.0)
        canvas.rectangle(box, (0, 0, 0))
        canvas.text((8, (box[1] + box[3]) / 2), f"J{j + 1} °", 11, "lm")
        canvas.text((right + 6, (box[1] + box[3]) / 2), f"{lo:g}..{hi:g}", 9, "lm")
        for tick in _nice_ticks(y0, y1, 4):
            ((_, ty),) = panel.to_px(np.array([[0.0, tick]]))
            canvas.lines(np.array([[left - 4, ty], [left, ty]]), (0, 0, 0), 1)
            canvas.text((left - 7, ty), f"{tick:g}", 9, "rm")
    bottom = top + 6 * (height + gap) - gap
    for tick in _nice_ticks(0.0, x_hi):
        ((tx, _),) = _Panel((0.0, x_hi, 0.0, 1.0), (left, top, right, bottom)).to_px(
            np.array([[tick, 0.0]])
        )
        canvas.lines(np.array([[tx, bottom], [tx, bottom + 4]]), (0, 0, 0), 1)
        canvas.text((tx, bottom + 7), f"{tick:g}", 9, "mt")
    canvas.text(((left + right) / 2, 928), "target (program order)", 11, "md")
    return canvas.png()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of equal values in mask (n,), overlapping by one so the
    drawn pieces join."""
    if len(mask) == 0:
        return []
    edges = np.flatnonzero(mask[1:] != mask[:-1]) + 1
    starts = np.r_[0, edges]
    ends = np.r_[edges, len(mask) - 1]
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
