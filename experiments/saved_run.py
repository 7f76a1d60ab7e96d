"""A finished run folder -> the overrides it ran with and its exported fruit cloud, for the scripts that re-read runs."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import OmegaConf

from fruitsplat.capture import Capture, Truth
from fruitsplat.cloud import Fill, FruitCloud, load_cloud


def run_overrides(run: Path) -> list[str]:
    """The command-line overrides the run was started with (RUN/.hydra/overrides.yaml), less Hydra's own."""
    return [o for o in OmegaConf.load(run / ".hydra" / "overrides.yaml") if not o.startswith("hydra.")]


def saved_cloud(run: Path, capture: Capture) -> FruitCloud:
    """The run's fruit_points.ply in the working frame of `capture` (the run's own, re-loaded), with the voxel size
    and fill its count read (metrics.json): the PLY is in the input frame and holds neither."""
    params = json.loads((run / "metrics.json").read_text())["count_params"]
    cloud = load_cloud(run / "fruit_points.ply", params["voxel"])
    cloud.fill = Fill(params["fill"])
    return cloud.transformed(capture.to_input.inverse())


def truth_by_cause(run: Path, truth: Truth) -> dict[str, list[int]]:
    """Indices into `truth` of the fruit on the tree and in the ROI, grouped by the run's miss cause (metrics.json's
    diagnosis; "no_point/VERDICT" for fruit without an exported point, "matched" for every fruit it counted)."""
    diagnosis = json.loads((run / "metrics.json").read_text())["diagnosis"]["fruit"]
    cause = {f["id"]: f["cause"] + (f"/{f['field']['verdict']}" if f.get("field") else "") for f in diagnosis}
    groups: dict[str, list[int]] = {}
    for k, fid in enumerate(truth.ids):
        if truth.on_tree[k] and truth.in_roi[k]:
            groups.setdefault(cause.get(int(fid), "matched"), []).append(k)
    return groups
