"""Rerun recordings: a run's capture, training curves, renders, clouds, clusters and metrics -> run.rrd.

The only module that imports rerun, so a run with `record=false` never loads it. Entity layout:
`world/` (the capture's working frame, z up when it is the canonical one: cameras, ROI, clouds,
centres), `curves/` (scalars over the `step` timeline), `heldout/` (renders of the first held-out
view), `summary` (metrics as Markdown).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import rerun as rr
import rerun.blueprint as rrb

TP_COLOUR, FP_COLOUR, FN_COLOUR = (40, 200, 60), (230, 40, 40), (250, 200, 0)
MISS_COLOURS = {  # one per evaluate.MISS_CAUSES
    "not_seen": (120, 120, 120), "outside_roi": (90, 60, 30), "no_point": (250, 200, 0), "outlier": (255, 120, 200),
    "pruned": (160, 80, 220), "merged": (0, 200, 230), "offset": (255, 140, 0)}


def _blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="scene"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="curves", name="training"),
                rrb.Horizontal(rrb.Spatial2DView(origin="heldout/rgb", name="render"),
                               rrb.Spatial2DView(origin="heldout/fruit", name="fruit probability"),
                               rrb.Spatial2DView(origin="heldout/depth", name="depth")),
                rrb.TextDocumentView(origin="summary", name="metrics"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _u8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


class RunRecorder:
    """Recorder (see backends.base.Recorder) that streams into an .rrd file."""

    def __init__(self, path: str | Path, images: int = 4, name: str = "fruitsplat"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.images = images
        self.rec = rr.RecordingStream(name)
        self.rec.save(str(self.path))
        self.rec.send_blueprint(_blueprint())

    # --- training curves ---------------------------------------------------------------------
    def scalar(self, name: str, step: int, value: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.log(f"curves/{name}", rr.Scalars([float(value)]))

    # --- inputs ------------------------------------------------------------------------------
    def capture(self, capture) -> None:
        rec, cams = self.rec, capture.cameras
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/roi", rr.Boxes3D(centers=[capture.roi.centre], sizes=[capture.roi.size]), static=True)
        shown = np.linspace(0, len(cams) - 1, min(self.images, len(cams))).round().astype(int)
        for i in shown:
            c2w = cams.c2w[i]
            path = "world/cameras/" + "".join(ch if ch.isalnum() else "_" for ch in Path(capture.names[i]).stem)
            rec.log(path, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=True)
            rec.log(path, rr.Pinhole(focal_length=[float(cams.fx[i]), float(cams.fy[i])],
                                     principal_point=[float(cams.cx[i]), float(cams.cy[i])],
                                     width=cams.width, height=cams.height, camera_xyz=rr.ViewCoordinates.RDF,
                                     image_plane_distance=0.3 * float(np.linalg.norm(capture.roi.size))), static=True)
            rec.log(f"{path}/image", rr.Image(_u8(capture.image(i))), static=True)
            if capture.masks is not None:
                rec.log(f"{path}/mask", rr.SegmentationImage((capture.masks[i] > 0.5).astype(np.uint8)), static=True)
        centres = np.array([c[:3, 3] for c in cams.c2w])
        rec.log("world/camera_centres", rr.Points3D(centres, radii=0.01 * float(np.linalg.norm(capture.roi.size)),
                                                    colors=(120, 120, 255)), static=True)

    # --- results -----------------------------------------------------------------------------
    def result(self, result, record: dict) -> None:
        from fruitsplat.count.colours import cluster_colours
        from fruitsplat.evaluate import match_map

        rec, capture, count = self.rec, result.capture, result.count
        render = result.backend.render(capture.cameras, 0)
        rec.log("heldout/rgb", rr.Image(_u8(render["rgb"])), static=True)
        rec.log("heldout/fruit", rr.Image(_u8(render["fruit"])), static=True)
        rec.log("heldout/depth", rr.DepthImage(render["depth"].astype(np.float32), meter=1.0), static=True)
        o, d = capture.cameras.rays(0)
        solid = render["alpha"].reshape(-1) > 0.5
        along_ray = render["depth"].reshape(-1) / (d @ capture.cameras.forward[0])  # depth is along the optical axis
        surface = o[solid] + d[solid] * along_ray[solid, None]
        rec.log("world/dense", rr.Points3D(surface, colors=_u8(render["rgb"].reshape(-1, 3)[solid]),
                                           radii=0.5 * result.cloud.voxel_size), static=True)
        cloud = result.cloud
        rec.log("world/fruit_cloud", rr.Points3D(cloud.points, colors=_u8(cloud.colors), radii=0.5 * cloud.voxel_size),
                static=True)
        labels, colours = cluster_colours(cloud, count)
        rec.log("world/clusters", rr.Points3D(cloud.points, colors=_u8(colours), radii=0.5 * cloud.voxel_size,
                                              class_ids=labels), static=True)
        radius = (count.params.radius if count.params else cloud.voxel_size * 8)
        centres = np.asarray(count.centres).reshape(-1, 3)
        if capture.truth is not None and result.metrics is not None:
            from fruitsplat.evaluate import truth_centres

            matched = match_map(centres, capture.truth, result.metrics["hungarian"]["gate"])
            tp = np.array([i in matched for i in range(len(centres))], bool)
            rec.log("world/centres/tp", rr.Points3D(centres[tp], colors=TP_COLOUR, radii=radius), static=True)
            rec.log("world/centres/fp", rr.Points3D(centres[~tp], colors=FP_COLOUR, radii=radius), static=True)
            truth = truth_centres(capture.truth)
            found = set(matched.values())
            ids = np.asarray(capture.truth.ids)[capture.truth.on_tree & capture.truth.in_roi]
            missed = np.array([j not in found for j in ids], bool)
            rec.log("world/centres/fn", rr.Points3D(truth[missed], colors=FN_COLOUR, radii=radius), static=True)
            if result.diagnosis:  # the same misses, one entity per cause, to toggle them one by one
                row_of = {int(k): n for n, k in enumerate(ids)}
                for cause, colour in MISS_COLOURS.items():
                    rows = [row_of[m["id"]] for m in result.diagnosis["fruit"] if m["cause"] == cause]
                    rec.log(f"world/missed/{cause}", rr.Points3D(truth[rows].reshape(-1, 3), colors=colour,
                                                                 radii=radius), static=True)
        else:
            rec.log("world/centres/predicted", rr.Points3D(centres, colors=TP_COLOUR, radii=radius), static=True)
        rec.log("summary", rr.TextDocument(metrics_markdown(record), media_type=rr.MediaType.MARKDOWN), static=True)
        rec.flush()

    def close(self) -> None:
        """Flush and close run.rrd; a second call does nothing."""
        if self.rec is None:
            return
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None


def metrics_markdown(record: dict) -> str:
    lines = [f"# {record.get('backend', '')}: {record['count']} fruit counted"]
    if record.get("truth") is not None:
        lines.append(f"truth {record['truth']} · precision {record['precision']:.3f} · recall {record['recall']:.3f} · "
                     f"F1 **{record['f1']:.3f}**")
    for k, v in (record.get("heldout") or {}).items():
        lines.append(f"- held-out {k}: {v:.3f}")
    for name, s in record.get("stages", {}).items():
        lines.append(f"- {name}: {s['seconds']:.1f} s" + (" (reused)" if s.get("reused") else ""))
    lines.append(f"- peak memory: {record.get('peak_rss_mb', 0):.0f} MB")
    for w in record.get("warnings", []):
        lines.append(f"- warning: {w}")
    return "\n\n".join(lines[:2]) + "\n\n" + "\n".join(lines[2:])


def write_comparison(runs: dict[str, Path], path: str | Path) -> Path:
    """One recording with every run's fruit cloud and centres side by side, under `runs/<label>/`."""
    import csv

    from fruitsplat.cloud import load_cloud

    rec = rr.RecordingStream("fruitsplat-compare")
    rec.save(str(path))
    views = []
    for label, run_dir in runs.items():
        safe = "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in label)
        cloud_path, csv_path = Path(run_dir) / "fruit_points.ply", Path(run_dir) / "fruits.csv"
        if cloud_path.is_file():
            cloud = load_cloud(cloud_path, voxel_size=0.0)
            rec.log(f"runs/{safe}/fruit_cloud", rr.Points3D(cloud.points, colors=_u8(cloud.colors)), static=True)
        if csv_path.is_file():
            with csv_path.open() as f:
                rows = list(csv.DictReader(f))
            xyz = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(-1, 3)
            rec.log(f"runs/{safe}/centres", rr.Points3D(xyz, colors=TP_COLOUR), static=True)
        views.append(rrb.Spatial3DView(origin=f"runs/{safe}", name=label))
    rec.send_blueprint(rrb.Blueprint(rrb.Grid(*views) if views else rrb.Spatial3DView(origin="runs")))
    rec.flush()
    rec.disconnect()
    return Path(path)


def entity_paths(path: str | Path) -> list[str]:
    """Entity paths stored in an .rrd file (for tests and for checking a recording)."""
    from rerun.chunk import RrdReader

    return sorted(RrdReader(str(path)).store().schema().entity_paths())
