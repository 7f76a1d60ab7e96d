"""Photos -> fruit masks: one interface over ground truth, mask files, a colour segmenter, a U-Net and Grounded-SAM.

`segment_capture(capture, cfg, fruit)` returns the capture with its masks (N, H, W) in [0, 1] replaced
by the segmenter's; computed masks are cached next to the dataset in the FruitNeRF layout.
"""

from fruitsplat.segment.config import (
    SEGMENTERS,
    ColorSegmentConfig,
    FilesSegmentConfig,
    GroundedSamSegmentConfig,
    GtSegmentConfig,
    HsvRange,
    SegmentConfig,
    UnetSegmentConfig,
)
from fruitsplat.segment.stage import make_segmenter, segment_capture

__all__ = ["SEGMENTERS", "ColorSegmentConfig", "FilesSegmentConfig", "GroundedSamSegmentConfig", "GtSegmentConfig",
           "HsvRange", "SegmentConfig", "UnetSegmentConfig", "make_segmenter", "segment_capture"]
