"""composite.c -> a loaded shared library (ctypes), built once per machine with the system C compiler; None where
it cannot be built, and the rasterizer keeps its pure-torch path.

No build tool and no torch headers are involved: the kernel takes raw float64/int64 pointers, so one `cc` call of
about a second builds it. The library is cached under `$FRUITSPLAT_CACHE/kernels` (default `~/.cache/fruitsplat`)
by a digest of the source, the compiler's identity and the flags, so an edited kernel or another compiler is
rebuilt, never reused; it is written to a temporary name and renamed into place, so a job that dies mid-build
leaves nothing half-written for the next one.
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

SOURCE = Path(__file__).with_name("composite.c")
# -O3 vectorises the per-pixel loops; no -march=native, so a cache shared between machines stays loadable, and no
# -ffast-math, which would change exp() and the comparisons the torch path makes
FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99"]
OPENMP = ["-fopenmp"]  # dropped where the compiler has no OpenMP (the kernel then runs on one thread)

_i64, _f64, _ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
_FORWARD = [_i64, _i64, _i64, _i64, *[_ptr] * 7, _f64, _f64, _f64, _ptr, _ptr, _ptr, ctypes.c_int]
_BACKWARD = [_i64, _i64, _i64, _i64, _i64, _i64, *[_ptr] * 7, _f64, _f64, *[_ptr] * 8, ctypes.c_int]
_BIN = [_i64, _i64, _i64, *[_ptr] * 5]


def kernel_dir() -> Path:
    return Path(os.environ.get("FRUITSPLAT_CACHE", "~/.cache/fruitsplat")).expanduser() / "kernels"


def _compiler() -> str | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    return cc if cc and shutil.which(cc) else None


def _identity(cc: str) -> str:
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else cc


def _build(cc: str, target: Path) -> None:
    """Compile SOURCE into `target` atomically, with OpenMP where the compiler has it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=".so")
    os.close(fd)
    try:
        for extra in (OPENMP, []):
            run = subprocess.run([cc, *FLAGS, *extra, str(SOURCE), "-o", tmp, "-lm"], capture_output=True,
                                 text=True, timeout=300)
            if run.returncode == 0:
                os.replace(tmp, target)
                return
        raise OSError(run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"{cc} failed")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.lru_cache(maxsize=None)
def load() -> ctypes.CDLL | None:
    """The compositing kernel, built if needed; None (with one line on stderr) where no compiler builds it."""
    cc = _compiler()
    if cc is None:
        print("fruitsplat: no C compiler found (set CC); the splat rasterizer uses its pure-torch path", file=sys.stderr)
        return None
    try:
        key = hashlib.blake2b(SOURCE.read_bytes() + "\0".join([_identity(cc), *FLAGS, platform.machine(),
                                                                 platform.system()]).encode(), digest_size=12)
        target = kernel_dir() / f"composite-{key.hexdigest()}.so"
        if not target.exists():
            _build(cc, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as e:
        print(f"fruitsplat: could not build the compositing kernel with {cc} ({e}); the splat rasterizer uses its "
              "pure-torch path", file=sys.stderr)
        return None
    lib.fs_composite_forward.argtypes, lib.fs_composite_forward.restype = _FORWARD, None
    lib.fs_composite_backward.argtypes, lib.fs_composite_backward.restype = _BACKWARD, ctypes.c_int
    lib.fs_bin.argtypes, lib.fs_bin.restype = _BIN, ctypes.c_int
    return lib
