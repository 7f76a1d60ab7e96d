"""fruitsplat: posed photos + fruit masks -> semantic radiance field -> fruit point cloud -> 3D fruit count."""

# Import order guard: if pycolmap is imported before numpy and cv2, later PNG writes can
# abort the process and glog's crash handler then hangs forever. Importing them here, before any
# module of ours can import pycolmap, makes the safe order hold for every user of the package.
import numpy  # noqa: F401  (must precede pycolmap)
import cv2  # noqa: F401  (must precede pycolmap)

from fruitsplat.deps import preload_libusb

preload_libusb()  # before anything (our code, a test, a notebook) imports open3d; see fruitsplat.deps

__version__ = "0.1.0"
