"""Frames in 3D: a Rerun recording (``rerun-sdk``, ``pip install mtlfw[viewer]``) of each frame's
point cloud, a layer per label or head, and its boxes, on a ``frame`` timeline.

    python -m mtlfw.predict ckpt=... viewer=rerun       # <out_dir>/predictions.rrd
    python -m mtlfw.show data=av2 data.root=... viewer=rerun count=10
    rerun predictions.rrd                               # opens it

The layers are the ones the BEV pictures draw (:class:`mtlfw.viz.PointLayer`, what each head's
``export`` gives): the same colours on the same points, one entity each under
``world/ego/points/<name>`` (toggle them in the viewer's tree); boxes under
``world/ego/boxes/<name>`` with their texts (score, class) as labels. Where a frame has a pose
(``world_SE3_ego``) the ego entity moves through the world along the timeline, so a sequence's
scans line up in one map.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mtlfw.viz import BoxLayer, PointLayer

#: the radius of a point in the viewer, metres
POINT_RADIUS = 0.04


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ImportError("viewer=rerun needs the Rerun SDK: pip install 'mtlfw[viewer]' (rerun-sdk)") from None
    return rr


def entity_name(title: str) -> str:
    """A layer title as an entity path part: ``"FG predicted (p >= 0.5)"`` -> ``fg_predicted_p_0_5``."""
    return re.sub(r"[^0-9a-z]+", "_", title.lower()).strip("_") or "layer"


class RerunRecording:
    """A Rerun recording written to ``out`` (an ``.rrd`` file) or streamed to a running viewer
    at ``connect`` (its gRPC address, e.g. ``rerun+http://127.0.0.1:9876/proxy``)."""

    def __init__(self, out: str | Path | None = None, connect: str | None = None, app_id: str = "mtlfw") -> None:
        if (out is None) == (connect is None):
            raise ValueError("RerunRecording: give exactly one of out (an .rrd file) and connect (a viewer's address)")
        rr = _rerun()
        self.rr = rr
        self.rec = rr.RecordingStream(app_id)
        self.out = Path(out) if out is not None else None
        #: where the recording goes: the .rrd file or the viewer's address
        self.target = str(self.out) if self.out is not None else str(connect)
        if self.out is not None:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.out))
        else:
            self.rec.connect_grpc(connect)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # the ego convention: x fwd, y left, z up

    def log_frame(self, index: int, points: np.ndarray, layers: Sequence[PointLayer] = (),
                  boxes: Sequence[tuple[str, BoxLayer]] = (), pose: np.ndarray | None = None) -> None:
        """Frame ``index`` of the timeline: ``points`` (N, 3+) in the ego frame, each layer's
        colours on them, each named box layer; ``pose`` (4, 4) world_SE3_ego where known."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(index))
        if pose is not None:
            pose = np.asarray(pose, dtype=np.float64)
            rec.log("world/ego", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float32)
        names: set[str] = set()
        for layer in layers:
            name = entity_name(layer.title)
            while name in names:
                name += "_"
            names.add(name)
            rec.log(f"world/ego/points/{name}", rr.Points3D(xyz, colors=layer.colours, radii=POINT_RADIUS))
        for name, bl in boxes:
            b = np.asarray(bl.boxes, dtype=np.float32).reshape(-1, 7)
            half = b[:, 6] / 2
            quats = np.stack([np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)], axis=1)
            rec.log(f"world/ego/boxes/{entity_name(name)}",
                    rr.Boxes3D(centers=b[:, :3], sizes=b[:, 3:6], quaternions=quats, colors=[bl.colour] * len(b),
                               labels=list(bl.texts) if bl.texts is not None else None))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def read_recording(path: str | Path) -> dict[int, dict[str, int]]:
    """What an ``.rrd`` holds, read back with Rerun's own reader: per frame, per entity, the
    number of points or boxes logged there (for tests and checks)."""
    _rerun()
    from rerun.chunk import RrdReader

    out: dict[int, dict[str, int]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        rb = chunk.to_record_batch()
        cols = rb.schema.names
        if "frame" not in cols:
            continue
        what = next((c for c in cols if c.endswith(("Points3D:positions", "Boxes3D:centers", "Transform3D:translation"))), None)
        if what is None:
            continue
        for frame, values in zip(rb.column("frame").to_pylist(), rb.column(what).to_pylist(), strict=True):
            out.setdefault(int(frame), {})[chunk.entity_path] = len(values) if values is not None else 0
    return out
