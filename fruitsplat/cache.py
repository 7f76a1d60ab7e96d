"""Caches: keys from content (arrays, folders, the code itself -> hex digests) and one lock per cache entry.

A cache keyed by a path or a config string hands back stale results when the files behind it change, so every
cache in fruitsplat (fits, masks, U-Net weights, synthetic datasets) keys on what it actually consumes. Jobs that
meet the same key at once (a sweep on a parallel launcher) take the entry's lock: one computes, the others wait
and then read its result.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
from pathlib import Path

import numpy as np

# Files up to this size are hashed whole (transforms.json, COLMAP models, mask lists); larger ones (images)
# by name, size and modification time, which any edit or copy changes.
FULL_HASH_BYTES = 1 << 20


def _hasher():
    return hashlib.blake2b(digest_size=16)


def digest(*parts) -> str:
    """Hex digest of JSON-able values and numpy arrays (dtype, shape and bytes), in order."""
    h = _hasher()
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"ndarray {a.dtype.str} {a.shape}".encode())
            h.update(memoryview(a).cast("B"))
        else:
            h.update(json.dumps(part, sort_keys=True, default=str).encode())
        h.update(b"\x00")
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def code_version(package: str = "fruitsplat") -> str:
    """The package version and a digest of its sources, Python and the C kernels it compiles (`package` may be a
    subpackage): an edit to the code that made a cached result makes another key."""
    import importlib

    import fruitsplat

    module = importlib.import_module(package)
    root = Path(module.__file__).resolve().parent
    h = _hasher()
    h.update(fruitsplat.__version__.encode())
    for path in sorted([*root.rglob("*.py"), *root.rglob("*.c")]):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def folder_fingerprint(root: str | Path, skip_prefixes: tuple[str, ...] = (".",)) -> str:
    """Digest of a folder's files: relative names, sizes and modification times, and the full bytes of small
    files. Entries whose first path part starts with one of `skip_prefixes` (hidden files, our own caches) are
    left out."""
    root = Path(root).expanduser().resolve()
    h = _hasher()
    h.update(str(root).encode())
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root)
        if any(part.startswith(skip_prefixes) for part in rel.parts):
            continue
        st = path.stat()
        h.update(f"{rel}\x00{st.st_size}\x00{st.st_mtime_ns}\x00".encode())
        if st.st_size <= FULL_HASH_BYTES:
            h.update(path.read_bytes())
    return h.hexdigest()


def capture_fingerprint(capture, masks: np.ndarray | None = None) -> str:
    """Digest of everything a fit reads from a Capture: pixels, masks, cameras, names, ROI, frame, fruit spec
    (and `masks`, e.g. the dataset's own ones that judge held-out views while training uses a segmenter's)."""
    cams = capture.cameras
    return digest(capture.images, np.zeros(0) if capture.masks is None else capture.masks,
                  cams.c2w, np.stack([cams.fx, cams.fy, cams.cx, cams.cy]), list(capture.names),
                  capture.roi.to_list(), capture.to_input.matrix(),
                  None if capture.fruit is None else repr(capture.fruit),
                  np.zeros(0) if masks is None else masks)


@contextlib.contextmanager
def entry_lock(entry: str | Path, what: str = "cache entry"):
    """Hold an exclusive lock on the cache entry `entry` (a file or folder path) for the block.

    The lock is the file `.<name>.lock` beside the entry, an advisory flock: the kernel drops it when its holder
    dies (kill -9 included), so a crashed job never leaves a lock behind."""
    entry = Path(entry)
    entry.parent.mkdir(parents=True, exist_ok=True)
    with open(entry.parent / f".{entry.name}.lock", "a+b") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"fruitsplat: waiting for another job on the same {what} ({entry})", flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield entry
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def load_tensors(path: Path, device, what: str) -> dict:
    """A torch checkpoint of tensors, numbers, strings, lists and dicts only (`weights_only`): a file a user
    hands in, or one in a cache anybody could write to, can never run code when it is read."""
    import pickle

    import torch

    from fruitsplat.errors import DatasetError

    try:
        state = torch.load(Path(path), map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DatasetError(f"{path}: not {what}, or one holding objects beyond tensors ({first})") from None
    if not isinstance(state, dict):
        raise DatasetError(f"{path}: not {what} (a {type(state).__name__}, expected a dict)")
    return state
