"""Optional-at-import heavy dependencies, loaded on first use with an error that says how to fix a broken install."""

from __future__ import annotations

import ctypes
import functools

from fruitsplat.errors import FruitsplatError

LIBUSB = "libusb-1.0.so.0"  # open3d's Linux wheels link it; slim Debian/Ubuntu images do not have it


@functools.lru_cache(maxsize=None)  # once a copy is loaded, every later dlopen of the soname finds it
def preload_libusb() -> str | None:
    """Make open3d importable on a Linux machine without the system libusb: when the loader cannot find
    LIBUSB, load the copy the `libusb-package` wheel ships, globally, so open3d's link to that soname resolves
    to it. Returns where libusb came from ("system", a path), or None where neither exists (or not Linux)."""
    try:
        ctypes.CDLL(LIBUSB)
        return "system"
    except OSError:
        pass
    try:
        import libusb_package
    except ImportError:
        return None
    path = libusb_package.get_library_path()
    if path is None:
        return None
    try:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except OSError:
        return None
    return str(path)


def open3d():
    """The open3d module (importing fruitsplat ran preload_libusb for the system library its wheel needs)."""
    try:
        import open3d as o3d
    except (OSError, ImportError) as e:  # "libusb-1.0.so.0: cannot open shared object file" is an ImportError
        raise FruitsplatError(
            f"open3d could not be loaded ({e}); reinstall fruitsplat (it brings libusb-package), or on "
            "Debian/Ubuntu install the system library with 'apt-get install -y libusb-1.0-0'"
        ) from None
    return o3d
