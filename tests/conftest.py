# The import order guard (see fruitsplat/__init__.py): numpy and cv2 before anything that may import pycolmap.
import numpy  # noqa: F401
import cv2  # noqa: F401
import fruitsplat  # noqa: F401
