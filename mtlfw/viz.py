"""Bird's-eye-view pictures: point layers (one panel each) and box layers (drawn on every panel).

Heads export their predictions as layers (:meth:`mtlfw.heads.base.Head.export`); the show
command draws a frame's labels the same way (:func:`label_layers`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image, ImageDraw

from mtlfw.geometry.boxes import box_corners_bev

GREY = (90, 90, 90)
UNKNOWN = (160, 0, 160)
#: colours of class ids 0, 1, 2, ... (binary labels use 0 -> grey, 1 -> the layer's colour)
#: the colour of a positive point of each binary label, in label pictures and prediction panels
LABEL_COLOURS = {"fg": (255, 80, 60), "da": (60, 200, 255), "gc": (120, 220, 80)}
PALETTE = np.array([(175, 145, 105), (255, 80, 60), (60, 200, 255), (120, 220, 80), (250, 190, 40), (190, 110, 255),
                    (40, 160, 120), (255, 140, 200), (150, 90, 40), (230, 230, 230)], np.uint8)


@dataclass
class PointLayer:
    """A panel: ``colours`` (N, 3) uint8 for the frame's points, ``title`` and an optional
    ``legend`` line."""

    title: str
    colours: np.ndarray
    legend: str = ""


@dataclass
class BoxLayer:
    """Boxes (M, 7) drawn in ``colour`` on every panel, optionally with a text per box (score)."""

    boxes: np.ndarray
    colour: tuple[int, int, int] = (255, 220, 0)
    texts: Sequence[str] | None = None


def viridis(v: np.ndarray) -> np.ndarray:
    anchors = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
    v = np.clip(np.nan_to_num(v), 0, 1) * (len(anchors) - 1)
    i = np.minimum(v.astype(int), len(anchors) - 2)
    f = (v - i)[:, None]
    return (anchors[i] * (1 - f) + anchors[i + 1] * f).astype(np.uint8)


def point_layer(title: str, values: np.ndarray, binary_colour: tuple[int, int, int] = (255, 80, 60),
                threshold: float | None = None) -> PointLayer:
    """A panel for per-point ``values`` of any label kind: binary ints (1 in ``binary_colour``),
    class ids (a palette), probabilities (``threshold`` makes them binary), scalar floats (a
    colour map between the 1st and 99th percentile), [0, 1] vectors of 3 (as RGB).
    Unknown values (-1, NaN) are purple."""
    v = np.asarray(values)
    n = v.shape[0]
    col = np.tile(np.array(GREY, np.uint8), (n, 1))
    legend = ""
    if v.ndim == 2 and v.shape[1] == 3:
        ok = np.isfinite(v).all(axis=1)
        col[ok] = (np.clip(v[ok], 0, 1) * 255).astype(np.uint8)
        col[~ok] = GREY
        return PointLayer(title, col, "x, y, z -> red, green, blue")
    if v.ndim != 1:
        v = v.reshape(n, -1)[:, 0]
    if threshold is not None and np.issubdtype(v.dtype, np.floating):
        v = np.where(np.isfinite(v), v >= threshold, -1).astype(np.int64)
    if np.issubdtype(v.dtype, np.integer) or v.dtype == np.bool_:
        v = v.astype(np.int64)
        known = v >= 0
        if known.any() and v[known].max() <= 1:
            col[v == 1] = binary_colour
        else:
            col[known] = PALETTE[v[known] % len(PALETTE)]
            legend = "classes: " + ", ".join(f"{c}" for c in np.unique(v[known]))
        col[~known] = UNKNOWN
        return PointLayer(title, col, legend)
    ok = np.isfinite(v)
    if ok.any():
        lo, hi = np.percentile(v[ok], 1), np.percentile(v[ok], 99)
        col[ok] = viridis((v[ok] - lo) / max(hi - lo, 1e-6))
        legend = f"{lo:.2f} .. {hi:.2f}"
    col[~ok] = UNKNOWN
    return PointLayer(title, col, legend)


def label_layers(frame) -> list[PointLayer]:
    """One panel per label of a :class:`~mtlfw.data.frame.Frame`, in label-name order."""
    return [point_layer(f"{k.upper()} label", v, LABEL_COLOURS.get(k, LABEL_COLOURS["fg"])) for k, v in sorted(frame.labels.items())]


def render_bev(points: np.ndarray, layers: Sequence[PointLayer], boxes: Sequence[BoxLayer] = (),
               bounds: Sequence[float] | None = None, px_per_m: float = 6.0, columns: int = 2) -> Image.Image:
    """Panels of ``layers`` side by side (``columns`` per row), each covering ``bounds`` =
    (x_min, y_min, x_max, y_max) metres (default: the points' extent), x forward pointing up."""
    pts = np.asarray(points)
    if bounds is None:
        if pts.shape[0]:
            lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
            bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        else:
            bounds = (-10.0, -10.0, 10.0, 10.0)
    x0, y0, x1, y1 = (float(b) for b in bounds[:4])
    h, w = max(int((x1 - x0) * px_per_m), 1), max(int((y1 - y0) * px_per_m), 1)
    u = ((y1 - pts[:, 1]) * px_per_m).astype(int)  # column: y to the left
    v = ((x1 - pts[:, 0]) * px_per_m).astype(int)  # row: x forward is up
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    layers = list(layers) or [PointLayer("points", np.tile(np.array(GREY, np.uint8), (pts.shape[0], 1)))]
    panels = []
    for layer in layers:
        img = np.zeros((h, w, 3), np.uint8)
        img[v[ok], u[ok]] = layer.colours[ok]
        im = Image.fromarray(img)
        draw = ImageDraw.Draw(im)
        for bl in boxes:
            if bl.boxes is None or len(bl.boxes) == 0:
                continue
            corners = box_corners_bev(torch.as_tensor(np.asarray(bl.boxes, np.float64)[:, :7])).numpy()
            for j, poly in enumerate(corners):
                xy = [((y1 - py) * px_per_m, (x1 - px) * px_per_m) for px, py in poly]
                draw.polygon(xy, outline=bl.colour)
                draw.line([xy[0], xy[3]], fill=(255, 0, 0))  # front edge
                if bl.texts is not None:
                    draw.text(xy[0], str(bl.texts[j]), fill=bl.colour)
        draw.text((6, 6), layer.title, fill=(255, 255, 255))
        if layer.legend:
            draw.text((6, 20), layer.legend, fill=(255, 255, 255))
        panels.append(im)
    cols = min(columns, len(panels))
    rows = (len(panels) + cols - 1) // cols
    out = Image.new("RGB", (cols * (w + 4), rows * (h + 4)), (40, 40, 40))
    for i, p in enumerate(panels):
        out.paste(p, ((i % cols) * (w + 4), (i // cols) * (h + 4)))
    return out
