"""Optional-at-import heavy dependencies, loaded on first use with an error that says how to fix a broken install."""

from __future__ import annotations

from fruitsplat.errors import FruitsplatError


def open3d():
    """The open3d module. Its wheel needs the system library libusb-1.0 (Debian/Ubuntu: libusb-1.0-0)."""
    try:
        import open3d as o3d
    except OSError as e:  # e.g. "libusb-1.0.so.0: cannot open shared object file"
        raise FruitsplatError(
            f"open3d could not be loaded ({e}); on Debian/Ubuntu install its system library with "
            "'apt-get install -y libusb-1.0-0'"
        ) from None
    return o3d
