"""The backends' compiled fast paths: `<name>.c` in this folder -> a loaded shared library (ctypes), built once per
machine with the system C compiler; None where it cannot be built, and the caller keeps its pure-torch path.

No build tool and no torch headers are involved: the kernels take raw pointers, so one `cc` call of about a second
builds one. A library is cached under `$FRUITSPLAT_CACHE/kernels/<uid>` (default `~/.cache/fruitsplat`) by a digest
of its source, the compiler's identity and the flags, so an edited kernel or another compiler is rebuilt, never
reused; it is written to a temporary name and renamed into place, so a job that dies mid-build leaves nothing
half-written for the next one.

Loading a library runs its code, so a cached one is loaded only from a folder of this user's that nobody else can
write to (owner-only, checked before every use; another user of a shared cache builds in a folder of their own),
and only when its bytes match the digest written beside it when this code built it. Anything else is rebuilt.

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
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

from fruitsplat.errors import ConfigError
from fruitsplat.io.images import umask

SOURCES = Path(__file__).parent
# -O3 vectorises the inner loops; no -march=native, so a cache shared between machines stays loadable, and no
# -ffast-math, which would change exp() and the comparisons the torch paths make
FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99"]
OPENMP = ["-fopenmp"]  # dropped where the compiler has no OpenMP (the kernels then run on one thread)

i64, f64, ptr, c_int = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p, ctypes.c_int


def kernel_dir() -> Path:
    """This user's folder of built kernels in the cache (`$FRUITSPLAT_CACHE`, default ~/.cache/fruitsplat)."""
    return Path(os.environ.get("FRUITSPLAT_CACHE", "~/.cache/fruitsplat")).expanduser() / "kernels" / str(os.getuid())


def private_dir(path: Path) -> Path | None:
    """`path` made if need be, owned by this user and writable by nobody else; None where it is not (a folder
    planted by someone else, or one opened up to others), which the caller must not load code from."""
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = path.lstat()
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return None
    return path


def compiler() -> list[str] | None:
    """The C compiler's command: $CC split as a shell would ("ccache gcc" is two words), else cc, gcc or clang."""
    cc = shlex.split(os.environ.get("CC", "")) or [c for c in ("cc", "gcc", "clang") if shutil.which(c)][:1]
    return cc if cc and shutil.which(cc[0]) else None


def _identity(cc: list[str]) -> str:
    out = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=30)
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else " ".join(cc)


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _build(cc: list[str], source: Path, target: Path) -> None:
    """Compile `source` into `target` atomically, with OpenMP where the compiler has it, and write the digest of
    the bytes built beside it (`<target>.sha256`), which `load` checks before it runs them."""
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.stem}.", suffix=".so")
    os.close(fd)
    try:
        for extra in (OPENMP, []):
            run = subprocess.run([*cc, *FLAGS, *extra, str(source), "-o", tmp, "-lm"], capture_output=True,
                                 text=True, timeout=300)
            if run.returncode == 0:
                os.chmod(tmp, 0o755 & ~umask())
                Path(f"{target}.sha256").write_text(file_digest(Path(tmp)))
                os.replace(tmp, target)
                return
        raise OSError(run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"{cc[0]} failed")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def library_name(source: Path, cc: list[str]) -> str:
    """`<name>-<digest>.so`: the digest of the source, the compiler's identity, the flags and the platform."""
    key = hashlib.blake2b(source.read_bytes() + "\0".join([_identity(cc), *FLAGS, platform.machine(),
                                                             platform.system()]).encode(), digest_size=12)
    return f"{source.stem}-{key.hexdigest()}.so"


def _trusted(target: Path) -> bool:
    """A built library this code wrote: a regular file of this user's, writable by nobody else, whose bytes match
    the digest written when it was built."""
    try:
        st, recorded = target.lstat(), Path(f"{target}.sha256").read_text().strip()
    except OSError:
        return False
    return (stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
            and recorded == file_digest(target))


@functools.lru_cache(maxsize=None)
def load(name: str, signatures: tuple[tuple[str, tuple, object], ...]) -> ctypes.CDLL | None:
    """The library built from `<name>.c`, with each (function, argtypes, restype) of `signatures` declared; None
    (with one line on stderr) where no compiler builds it or what it built does not load."""
    cc = compiler()
    if cc is None:
        given = os.environ.get("CC")
        print(f"fruitsplat: no C compiler found ({f'CC={given!r} is not on PATH' if given else 'set CC'}); the "
              f"{name} kernel's pure-torch path runs instead", file=sys.stderr)
        return None
    source = SOURCES / f"{name}.c"
    folder = private_dir(kernel_dir())
    private = folder is None  # the cache's folder is not ours alone: build in a fresh folder of this process's
    if private:
        print(f"fruitsplat: {kernel_dir()} is not a folder only you can write to; the {name} kernel is built for "
              "this run alone", file=sys.stderr)
        folder = Path(tempfile.mkdtemp(prefix="fruitsplat-kernels-"))
    try:
        return _load_from(folder, name, source, cc, signatures)
    finally:
        if private:
            shutil.rmtree(folder, ignore_errors=True)  # a loaded library stays mapped


def _load_from(folder: Path, name: str, source: Path, cc: list[str], signatures) -> ctypes.CDLL | None:
    target = folder / library_name(source, cc)
    try:
        if not _trusted(target):
            _build(cc, source, target)
    except (OSError, subprocess.SubprocessError) as e:
        print(f"fruitsplat: could not build the {name} kernel with {' '.join(cc)} ({e}); its pure-torch path runs "
              "instead", file=sys.stderr)
        return None
    try:
        lib = ctypes.CDLL(str(target))
    except OSError:
        try:  # a library that does not load (another libc, a damaged disk) is built once more
            _build(cc, source, target)
            lib = ctypes.CDLL(str(target))
        except (OSError, subprocess.SubprocessError) as e:
            print(f"fruitsplat: the {name} kernel built with {' '.join(cc)} does not load ({e}); its pure-torch path "
                  "runs instead", file=sys.stderr)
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
        raise ConfigError(f"{key}=c: the {name} kernel could not be built or loaded (see the line above); set "
                          f"{key}=auto to fall back to torch, or CC to a working C compiler")
    return lib
