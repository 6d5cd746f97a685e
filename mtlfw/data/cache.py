"""An on-disk cache of frames (``.npz``): atomic writes, torn files detected, stale temporaries
of killed writers removed. Used by the synthetic world and the Argoverse 2 reader."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from mtlfw.data.frame import DEFAULT_CLASSES, Frame
from mtlfw.files import atomic_path, pid_alive

LOAD_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)

log = logging.getLogger("mtlfw.cache")

#: cache folders that could not be written (read-only, full): said once, then run uncached
_UNWRITABLE: set[Path] = set()


def cache_root() -> Path:
    """``$MTLFW_CACHE_DIR`` or ``~/.cache/mtlfw``."""
    return Path(os.environ.get("MTLFW_CACHE_DIR", Path.home() / ".cache" / "mtlfw"))


def cache_folder(cache_dir: str | Path | None, name: str) -> Path | None:
    """A reader's cache folder: ``"default"`` is ``cache_root() / name``, a path is itself,
    None is no cache."""
    if cache_dir is None or cache_dir == "":
        return None
    return cache_root() / name if cache_dir == "default" else Path(cache_dir)


def source_keyed_path(folder: Path | None, sources, **key) -> Path | None:
    """Where a frame derived from the files ``sources`` is cached in ``folder`` (None: no
    cache): named by a hash of each source that exists (resolved path, size, modification time)
    and of ``key`` (the label version, the settings the derivation depends on), so that a changed
    file or setting derives the frame again."""
    if folder is None:
        return None
    stamp = [(str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns) for f in sources if f.exists()]
    text = json.dumps({**key, "files": stamp}, sort_keys=True)
    return folder / f"{hashlib.sha1(text.encode()).hexdigest()[:20]}.npz"


def cached(path: Path | None, make) -> Frame:
    """The frame cached at ``path``, else ``make()`` written there (None: no cache). A torn or
    corrupt file is made again; stale temporaries of killed writers are removed first."""
    if path is None:
        return make()
    if path.is_file():
        try:
            return load_frame(path)
        except LOAD_ERRORS:
            _discard(path)
    elif path.exists() or path.is_symlink():  # a folder, a dangling link, a pipe: not ours to read
        _move_aside(path)
    frame = make()
    if path.parent in _UNWRITABLE:
        return frame
    try:
        remove_stale_temporaries(path.parent) if path.parent.exists() else None
        save_frame(frame, path)
    except OSError as e:  # a read-only or full cache: the run goes on uncached, said once
        _UNWRITABLE.add(path.parent)
        log.warning("cannot write the frame cache %s (%s: %s): frames are derived again each time they are read",
                    path.parent, type(e).__name__, e.strerror or e)
    return frame


def _discard(path: Path) -> None:
    """A torn or corrupt cache file: removed, so that it is made again."""
    try:
        path.unlink(missing_ok=True)
    except OSError:
        _move_aside(path)


def _move_aside(path: Path) -> None:
    """Something in the cache folder that is not a cache file: renamed out of the way (kept, in
    case it is someone's) and said so; where even that fails, the frame is made uncached."""
    aside = path.with_name(f"{path.name}.invalid-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    try:
        path.rename(aside)
    except OSError as e:
        log.warning("cache entry %s is not a readable file and cannot be moved aside (%s): deriving it uncached",
                    path, e.strerror or e)
        return
    log.warning("cache entry %s was not a cache file (%s): moved to %s; the frame is derived again", path,
                "a folder" if aside.is_dir() else "not a regular file", aside.name)


def remove_stale_temporaries(folder: Path) -> None:
    """Remove ``*.<pid>.tmp.npz`` files (:func:`mtlfw.files.atomic_path`'s temporaries) whose
    writer process no longer runs (a killed writer)."""
    for tmp in folder.glob("*.tmp.npz"):
        parts = tmp.name.split(".")
        try:
            pid = int(parts[-3])
        except (IndexError, ValueError):
            continue
        if pid != os.getpid() and not pid_alive(pid):
            tmp.unlink(missing_ok=True)


def save_frame(frame: Frame, path: Path) -> None:
    arrays = {"points": frame.points, "boxes": frame.boxes, "box_labels": frame.box_labels}
    arrays.update({f"label_{k}": v for k, v in frame.labels.items()})
    arrays.update({f"attr_{k}": v for k, v in frame.attributes.items()})
    if frame.pose is not None:
        arrays["pose"] = frame.pose
    # a failed write (disk full, a kill) leaves no torn file behind; a cache file is made again
    # if lost, so it is not flushed to disk first
    with atomic_path(path, fsync=False) as tmp:
        np.savez(tmp, meta=json.dumps(frame.meta), classes=json.dumps(list(frame.class_names)), **arrays)


def load_frame(path: Path) -> Frame:
    with np.load(path) as z:
        labels = {k[6:]: z[k] for k in z.files if k.startswith("label_")}
        attributes = {k[5:]: z[k] for k in z.files if k.startswith("attr_")}
        return Frame(points=z["points"], boxes=z["boxes"], box_labels=z["box_labels"], labels=labels, attributes=attributes,
                     class_names=tuple(json.loads(str(z["classes"]))) if "classes" in z.files else DEFAULT_CLASSES,
                     pose=z["pose"] if "pose" in z.files else None, meta=json.loads(str(z["meta"])))
