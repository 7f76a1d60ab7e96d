"""A config with `row.tree` and `row.layout` -> the Capture of that tree: only the views that see it, in the row
frame, with the tree's ROI; what one job of `fruitsplat-row` fits like any single tree."""

from __future__ import annotations

from dataclasses import replace

from fruitsplat.capture import ROI, Capture
from fruitsplat.errors import ConfigError
from fruitsplat.orient import FrameMode
from fruitsplat.row.layout import read_layout


def in_own_frame(data):
    """The `data` config that reads a dataset in its own frame with no ROI: a row's frame and ROIs are the layout's."""
    return replace(data, roi=None, frame=replace(data.frame, mode=FrameMode.input))


def tree_capture(conf, mask_dir=None) -> Capture:
    """Load the views of tree `conf.row.tree` of the layout `conf.row.layout` and place them in the row frame."""
    from fruitsplat.io import load_capture

    if not conf.row.layout:
        raise ConfigError("row.tree is set but row.layout is not; give the row.json that fruitsplat-row wrote")
    layout = read_layout(conf.row.layout)
    tree = layout.tree(conf.row.tree)
    # the views are the layout's choice and the frame is the row's
    capture = load_capture(in_own_frame(conf.data), conf.scene, conf.cameras, conf.render, mask_dir=mask_dir, names=tree.views)
    placed = capture.transformed(layout.to_row)
    placed.roi = ROI.from_list(tree.roi)
    if placed.truth is not None:  # the job's own scores are against the fruit in its ROI
        placed.truth = replace(placed.truth, in_roi=placed.roi.contains(placed.truth.centres))
    placed.source = replace(capture.source, roi="row.json", row={"layout": str(conf.row.layout), "tree": tree.id})
    return placed
