"""A row's count -> counts.png (a bar per tree, the truth beside it when known) and run.rrd (the row in 3D)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

BAR, GAP, HEIGHT, MARGIN = 36, 18, 240, 40  # pixels
COUNT_COLOUR, TRUTH_COLOUR = (60, 60, 220), (150, 150, 150)  # BGR: red bars, grey truth


def counts_plot(path: Path, trees: list[int], counts: list[int], truth: list[int] | None = None) -> None:
    """A bar chart of the count per tree (and the true count as a grey bar beside each), written as PNG."""
    from fruitsplat.io.images import write_bytes_atomic

    top = max([1, *counts, *(truth or [])])
    width = 2 * MARGIN + len(trees) * (BAR * (2 if truth else 1) + GAP)
    image = np.full((HEIGHT + 2 * MARGIN, width, 3), 255, np.uint8)
    base = HEIGHT + MARGIN
    for k, tree in enumerate(trees):
        x = MARGIN + k * (BAR * (2 if truth else 1) + GAP)
        bars = [(counts[k], COUNT_COLOUR)] + ([(truth[k], TRUTH_COLOUR)] if truth else [])
        for j, (value, colour) in enumerate(bars):
            h = int(round(HEIGHT * value / top))
            cv2.rectangle(image, (x + j * BAR, base - h), (x + (j + 1) * BAR - 4, base), colour, -1)
            cv2.putText(image, str(value), (x + j * BAR, base - h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(image, f"tree {tree}", (x, base + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    legend = "count (red)" + (", truth (grey)" if truth else "")
    cv2.putText(image, f"fruit per tree: {legend}", (MARGIN, MARGIN - 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    ok, buf = cv2.imencode(".png", image)
    write_bytes_atomic(path, buf.tobytes())


def record_row(path: Path, layout, merged, capture, runs, row_dir: Path) -> None:
    """run.rrd of the row in its frame (z up): the cameras, each tree's cell and fruit cloud, the counted fruit
    coloured by tree."""
    import rerun as rr

    from fruitsplat.deps import open3d
    from fruitsplat.row.merge import tree_folder

    rec = rr.RecordingStream("fruitsplat-row")
    rec.save(str(path))
    cams = capture.cameras.transformed(layout.to_row)
    rec.log("world/cameras", rr.Points3D(cams.centres, colors=(90, 90, 230), radii=0.03), static=True)
    palette = np.array([(230, 60, 60), (60, 160, 60), (60, 90, 230), (230, 160, 0), (160, 60, 200), (0, 170, 190)])
    for k, t in enumerate(layout.trees):
        colour = palette[k % len(palette)]
        lo, hi = np.array(t.roi[:3]), np.array(t.roi[3:])
        cell_lo, cell_hi = np.r_[t.cell[0], lo[1:]], np.r_[t.cell[1], hi[1:]]
        rec.log(f"world/trees/{t.id}/cell", rr.Boxes3D(centers=[(cell_lo + cell_hi) / 2], sizes=[cell_hi - cell_lo],
                                                      colors=[colour], labels=[f"tree {t.id}"]), static=True)
        cloud_path = tree_folder(row_dir, t.id) / "fruit_points.ply"
        run = next(r for r in runs if r.id == t.id)
        if run.status == "complete" and cloud_path.is_file():
            points = np.asarray(open3d().io.read_point_cloud(str(cloud_path)).points)
            rec.log(f"world/trees/{t.id}/fruit_cloud", rr.Points3D(layout.to_row.apply_points(points), colors=colour,
                                                                   radii=0.004), static=True)
        mine = merged.centres[merged.tree == t.id]
        rec.log(f"world/trees/{t.id}/fruit", rr.Points3D(mine, colors=colour, radii=max(merged.radius, 0.01)),
                static=True)
    rec.flush()
    rec.disconnect()
