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
    """The package version and a digest of the sources that `package` (a module or subpackage) runs: its own
    Python and C files and those of every fruitsplat module it imports, directly or not (found by reading the
    import statements, function-level ones included). An edit to the code that made a cached result makes another
    key; an edit elsewhere (the counter, the exporter, for a fit) does not."""
    import fruitsplat

    h = _hasher()
    h.update(fruitsplat.__version__.encode())
    root = Path(fruitsplat.__file__).resolve().parent
    for path in sorted(_sources_run_by(package)):
        h.update(str(path.relative_to(root) if path.is_relative_to(root) else path.name).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _module_files(name: str, whole: bool) -> list[tuple[Path, str]]:
    """(source file, the package its relative imports start from) of a module (a package's __init__.py), or
    with `whole` of every file of the package (with its C kernels)."""
    import importlib.util

    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        return []
    origin = Path(spec.origin).resolve()
    if origin.name != "__init__.py":
        return [(origin, name.rpartition(".")[0])]
    if not whole:
        return [(origin, name)]
    folder = origin.parent
    return [(path, ".".join((name, *path.relative_to(folder).parts[:-1])))
            for path in [*folder.rglob("*.py"), *folder.rglob("*.c")]]


def _sources_run_by(package: str) -> set[Path]:
    """`package`'s files and those of the fruitsplat modules they import, transitively."""
    import ast

    top = package.split(".")[0]
    todo, seen = [package], set()
    files: set[Path] = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo += [".".join(name.split(".")[:k]) for k in range(1, name.count(".") + 1)]  # parents run first
        for path, here in _module_files(name, whole=name == package):
            files.add(path)
            if path.suffix != ".py":
                continue
            for node in ast.walk(ast.parse(path.read_bytes())):
                if isinstance(node, ast.Import):
                    todo += [a.name for a in node.names if a.name.split(".")[0] in (top, "fruitsplat")]
                elif isinstance(node, ast.ImportFrom):
                    base = node.module or ""
                    if node.level:
                        anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                        base = ".".join([*anchor, *filter(None, [base])])
                    if base.split(".")[0] in (top, "fruitsplat"):
                        todo.append(base)
                        todo += [f"{base}.{a.name}" for a in node.names if _is_module(f"{base}.{a.name}")]
    return files


def _is_module(name: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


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
    """Digest of everything a fit reads from a Capture: pixels, masks, cameras, names, ROI, frame, fruit spec,
    the sparse points both backends start from (and `masks`, e.g. the dataset's own ones that judge held-out
    views while training uses a segmenter's)."""
    cams = capture.cameras
    return digest(capture.images, np.zeros(0) if capture.masks is None else capture.masks,
                  np.zeros(0) if capture.points is None else np.asarray(capture.points),
                  cams.c2w, np.stack([cams.fx, cams.fy, cams.cx, cams.cy]), list(capture.names),
                  capture.roi.to_list(), capture.to_input.matrix(),
                  None if capture.fruit is None else repr(capture.fruit),
                  np.zeros(0) if masks is None else masks)


# How long a job waits for another job's lock on the same cache entry before it gives up (seconds; 0: forever).
# Root config key `lock_wait_s`, set by the entry points through `configure_locks`.
LOCK_WAIT_S = 3 * 3600.0
LOCK_POLL_S = 1.0
_unlocked_warned: set[str] = set()


def configure_locks(wait_s: float) -> None:
    global LOCK_WAIT_S
    LOCK_WAIT_S = float(wait_s)


def _holder(f) -> str:
    """Who holds a lock, as its holder wrote it into the lock file: 'pid N on HOST since TIME (COMMAND)'."""
    try:
        f.seek(0)
        text = f.read().decode(errors="replace").strip()
    except OSError:
        text = ""
    return text or "another process"


@contextlib.contextmanager
def entry_lock(entry: str | Path, what: str = "cache entry", wait_s: float | None = None):
    """Hold an exclusive lock on the cache entry `entry` (a file or folder path) for the block.

    The lock is the file `.<name>.lock` beside the entry, an advisory flock: the kernel drops it when its holder
    dies (kill -9 included), so a crashed job never leaves a lock behind. The holder writes who it is into the
    file, so a job that waits can say whom for; it gives up after `wait_s` (default LOCK_WAIT_S; 0: never) with a
    LockTimeout naming the holder (a job stopped with Ctrl-Z holds its locks). On a file system without working
    locks (NFS mounted nolock, some CIFS) it says so once and goes on unlocked."""
    import errno
    import os
    import socket
    import sys
    import time

    from fruitsplat.errors import LockTimeout

    entry = Path(entry)
    entry.parent.mkdir(parents=True, exist_ok=True)
    wait_s = LOCK_WAIT_S if wait_s is None else wait_s
    lock_path = entry.parent / f".{entry.name}.lock"
    try:
        f = open(lock_path, "a+b")
    except PermissionError:  # another user's lock file in a shared cache: flock needs only a read-only open
        f = open(lock_path, "rb")
    with f:
        start, said = time.monotonic(), False
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                locked = True
                break
            except BlockingIOError:
                waited = time.monotonic() - start
                if wait_s and waited >= wait_s:
                    raise LockTimeout(f"{entry}: gave up after {waited:.0f} s waiting for the {what}, held by "
                                      f"{_holder(f)}; if that job is stopped (Ctrl-Z), resume or end it, or set "
                                      "lock_wait_s=0 to wait without end") from None
                if not said:
                    print(f"fruitsplat: waiting for another job on the same {what} ({entry}), held by {_holder(f)}",
                          flush=True)
                    said = True
                time.sleep(LOCK_POLL_S)
            except OSError as e:
                if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    raise
                if str(entry.parent) not in _unlocked_warned:
                    _unlocked_warned.add(str(entry.parent))
                    print(f"fruitsplat: file locks do not work in {entry.parent} ({os.strerror(e.errno)}); going on "
                          "without them: jobs that meet on one cache entry there may both compute it", file=sys.stderr)
                locked = False
                break
        writable = f.mode != "rb"
        if locked and writable:
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')} "
                    f"({' '.join(sys.argv)[:200]})".encode())
            f.flush()
        try:
            yield entry
        finally:
            if locked:
                if writable:
                    f.truncate(0)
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
