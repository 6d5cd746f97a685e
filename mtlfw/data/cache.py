"""An on-disk cache of frames: atomic writes, torn or corrupt files detected, stale temporaries of
killed writers removed. Used by the synthetic world and every real data set's reader.

A cached frame is one ``.frame`` file: an 8-byte magic, the length of a JSON header (the frame's
meta, classes, and per array its name, dtype, shape and offset), the header, then the arrays'
raw bytes, 64-byte aligned. It is read with one ``readinto`` and viewed in place (no zip member
parsing, no CRC-32 over every byte, which made ``.npz`` frames 15x slower to read than their
points alone); a file whose size or XOR-64 checksum of the data does not match its header is
corrupt, and is made again (the checksum is verified at a process's first read of a file, and
again whenever the file changes)."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from mtlfw.data.frame import DEFAULT_CLASSES, Frame
from mtlfw.files import atomic_path, pid_alive

LOAD_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)
#: the suffix of a cached frame, and the magic its file starts with
FRAME_SUFFIX = ".frame"
MAGIC = b"MTLFRM1\n"
_ALIGN = 64

log = logging.getLogger("mtlfw.cache")

#: cache folders that could not be written (read-only, full): said once, then run uncached
_UNWRITABLE: set[Path] = set()
#: cache files whose checksum this process has verified, as (path, inode, size, mtime): a file is
#: only ever replaced (a new inode) or changed (a new mtime), so a later read of the same file
#: skips the checksum (every epoch after the first reads each frame again)
_VERIFIED: set[tuple[str, int, int, int]] = set()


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
    cache): named by a hash of each source that exists (absolute path, size, modification time)
    and of ``key`` (the label version, the settings the derivation depends on), so that a changed
    file or setting derives the frame again."""
    if folder is None:
        return None
    stamp = []
    for f in sources:  # one stat per file, no symlink walk: this runs at every read of a cached frame
        try:
            st = os.stat(f)
        except (FileNotFoundError, NotADirectoryError):
            continue
        stamp.append((os.path.abspath(f), st.st_size, st.st_mtime_ns))
    text = json.dumps({**key, "files": stamp}, sort_keys=True)
    return folder / f"{hashlib.sha1(text.encode()).hexdigest()[:20]}{FRAME_SUFFIX}"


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
    """Remove ``*.<pid>.tmp.frame`` files (:func:`mtlfw.files.atomic_path`'s temporaries) whose
    writer process no longer runs (a killed writer)."""
    for tmp in [*folder.glob(f"*.tmp{FRAME_SUFFIX}"), *folder.glob("*.tmp.npz")]:
        parts = tmp.name.split(".")
        try:
            pid = int(parts[-3])
        except (IndexError, ValueError):
            continue
        if pid != os.getpid() and not pid_alive(pid):
            tmp.unlink(missing_ok=True)


def _checksum(data: memoryview) -> int:
    """XOR of the data as 64-bit words (its length is a multiple of 8): cheap, and any torn
    write or flipped byte changes it."""
    return int(np.bitwise_xor.reduce(np.frombuffer(data, np.uint64))) if len(data) else 0


def save_frame(frame: Frame, path: Path) -> None:
    """Write ``frame`` to ``path`` (the ``.frame`` format, see the module's docstring), atomically."""
    arrays = {"points": frame.points, "boxes": frame.boxes, "box_labels": frame.box_labels}
    arrays.update({f"label_{k}": v for k, v in frame.labels.items()})
    arrays.update({f"attr_{k}": v for k, v in frame.attributes.items()})
    if frame.pose is not None:
        arrays["pose"] = np.asarray(frame.pose)
    entries, parts, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.hasobject:
            raise ValueError(f"save_frame: array {name!r} holds Python objects ({a.dtype}); only numbers are cached")
        entries.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset})
        parts.append((offset, a))
        offset += -(-a.nbytes // _ALIGN) * _ALIGN
    data = bytearray(offset)
    for at, x in parts:
        data[at:at + x.nbytes] = x.tobytes()
    header = json.dumps({"meta": frame.meta, "classes": list(frame.class_names), "arrays": entries, "data": offset,
                         "check": _checksum(memoryview(data))}).encode()
    start = -(-(len(MAGIC) + 8 + len(header)) // _ALIGN) * _ALIGN
    head = MAGIC + len(header).to_bytes(8, "little") + header
    # a failed write (disk full, a kill) leaves no torn file behind; a cache file is made again
    # if lost, so it is not flushed to disk first
    with atomic_path(path, fsync=False) as tmp, open(tmp, "wb") as f:
        f.write(head + b"\0" * (start - len(head)))
        f.write(data)


def load_frame(path: Path) -> Frame:
    """The frame :func:`save_frame` wrote; a file that is not one, or torn, or corrupt, is a
    ValueError naming it."""
    path = Path(path)
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        size = st.st_size
        buf = np.empty(size, np.uint8)  # not a bytearray: no zero-filling before the read
        if f.readinto(memoryview(buf)) != size:
            raise ValueError(f"{path}: could not read its {size} bytes")
    stamp = (str(path), st.st_ino, size, st.st_mtime_ns)
    if buf[: len(MAGIC)].tobytes() != MAGIC:
        raise ValueError(f"{path}: not a cached frame (no {MAGIC!r} magic)")
    n = int.from_bytes(buf[len(MAGIC): len(MAGIC) + 8].tobytes(), "little")
    try:
        header = json.loads(buf[len(MAGIC) + 8: len(MAGIC) + 8 + n].tobytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: its header is not readable ({e})") from None
    start = -(-(len(MAGIC) + 8 + n) // _ALIGN) * _ALIGN
    data = memoryview(buf[start:])
    if len(data) != header["data"] or (stamp not in _VERIFIED and _checksum(data) != header["check"]):
        raise ValueError(f"{path}: torn or corrupt (its data does not match its header)")
    _VERIFIED.add(stamp)
    arrays = {}
    for e in header["arrays"]:
        shape = tuple(e["shape"])
        arrays[e["name"]] = np.frombuffer(data, np.dtype(e["dtype"]), math.prod(shape), e["offset"]).reshape(shape)
    labels = {k[6:]: v for k, v in arrays.items() if k.startswith("label_")}
    attributes = {k[5:]: v for k, v in arrays.items() if k.startswith("attr_")}
    return Frame(points=arrays["points"], boxes=arrays["boxes"], box_labels=arrays["box_labels"], labels=labels,
                 attributes=attributes, class_names=tuple(header.get("classes") or DEFAULT_CLASSES),
                 pose=arrays.get("pose"), meta=header["meta"])
