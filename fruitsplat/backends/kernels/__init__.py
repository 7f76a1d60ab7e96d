"""The backends' compiled fast paths: `<name>.c` in this folder -> a loaded shared library (ctypes), built once per
machine with the system C compiler; None where it cannot be built, and the caller keeps its pure-torch path.

No build tool and no torch headers are involved: the kernels take raw pointers, so one `cc` call of about a second
builds one. A library is cached under `$FRUITSPLAT_CACHE/kernels` (default `~/.cache/fruitsplat`) by a digest of
its source, the compiler's identity and the flags, so an edited kernel or another compiler is rebuilt, never
reused; it is written to a temporary name and renamed into place, so a job that dies mid-build leaves nothing
half-written for the next one.

    composite.c  the splat rasterizer's binning and compositing, forward and backward (splat/rasterize.py)
    grid.c       the NeRF's trilinear dense-grid lookup, forward and backward (nerf/grid.py)
    field.c      the splat field's point query and support test, which the exporter calls (splat/field.py)
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCES = Path(__file__).parent
# -O3 vectorises the inner loops; no -march=native, so a cache shared between machines stays loadable, and no
# -ffast-math, which would change exp() and the comparisons the torch paths make
FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99"]
OPENMP = ["-fopenmp"]  # dropped where the compiler has no OpenMP (the kernels then run on one thread)

i64, f64, ptr, c_int = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p, ctypes.c_int


def kernel_dir() -> Path:
    return Path(os.environ.get("FRUITSPLAT_CACHE", "~/.cache/fruitsplat")).expanduser() / "kernels"


def compiler() -> str | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    return cc if cc and shutil.which(cc) else None


def _identity(cc: str) -> str:
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else cc


def _build(cc: str, source: Path, target: Path) -> None:
    """Compile `source` into `target` atomically, with OpenMP where the compiler has it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=".so")
    os.close(fd)
    try:
        for extra in (OPENMP, []):
            run = subprocess.run([cc, *FLAGS, *extra, str(source), "-o", tmp, "-lm"], capture_output=True,
                                 text=True, timeout=300)
            if run.returncode == 0:
                os.replace(tmp, target)
                return
        raise OSError(run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"{cc} failed")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.lru_cache(maxsize=None)
def load(name: str, signatures: tuple[tuple[str, tuple, object], ...]) -> ctypes.CDLL | None:
    """The library built from `<name>.c`, with each (function, argtypes, restype) of `signatures` declared; None
    (with one line on stderr) where no compiler builds it."""
    cc = compiler()
    if cc is None:
        print(f"fruitsplat: no C compiler found (set CC); the {name} kernel's pure-torch path runs instead",
              file=sys.stderr)
        return None
    source = SOURCES / f"{name}.c"
    try:
        key = hashlib.blake2b(source.read_bytes() + "\0".join([_identity(cc), *FLAGS, platform.machine(),
                                                                 platform.system()]).encode(), digest_size=12)
        target = kernel_dir() / f"{name}-{key.hexdigest()}.so"
        if not target.exists():
            _build(cc, source, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as e:
        print(f"fruitsplat: could not build the {name} kernel with {cc} ({e}); its pure-torch path runs instead",
              file=sys.stderr)
        return None
    for function, argtypes, restype in signatures:
        getattr(lib, function).argtypes, getattr(lib, function).restype = list(argtypes), restype
    return lib


def pick(mode: str, usable: bool, name: str, signatures: tuple, key: str) -> ctypes.CDLL | None:
    """The kernel a config key asks for: None for mode "torch" or where the tensors do not suit it (`usable`
    False), the loaded library for "auto" and "c" where it builds; "c" raises where it does not."""
    if mode == "torch" or not usable:
        return None
    lib = load(name, signatures)
    if lib is None and mode == "c":
        raise RuntimeError(f"{key}=c: the {name} kernel could not be built (see the line above)")
    return lib
