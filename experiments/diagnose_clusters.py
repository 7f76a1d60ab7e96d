"""Where a run's false positives sit among the counter's clusters, and who chose each split's fruit count.

    python experiments/diagnose_clusters.py RUN_DIR [overrides ...]

A run folder of a synthetic scene (it needs the truth). Recounts the run's saved fruit_points.ply with this code's
counter (overrides apply on top of the run's own) and prints:
- the false positives by cause (evaluate.explain) and by the kind of cluster that counted them;
- for false single clusters: how many of their points lie off every fruit (farther than OFF_FRUIT_RADII long
  semi-axes from every truth centre), what became of the nearest truth fruit, and its distance in its radii;
- for every cluster the split searched: whether the views' instances or the shape alone chose k, and k minus the
  truth fruit holding at least FRUIT_SHARE of the cluster's points (over / under / exact).
Writes nothing.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import fruitsplat.count.cascade as cascade
from fruitsplat.config import compose
from fruitsplat.evaluate import explain, match_map
from fruitsplat.pipeline import count_stage, evaluate_stage, known_size, load_stage
from saved_run import run_overrides, saved_cloud  # this folder, first on the path of a script

OFF_FRUIT_RADII = 1.3  # a point farther than this from every fruit centre is on none (the cloud's blur included)
FRUIT_SHARE = 0.05  # a truth fruit is in a cluster when this share of the cluster's points is on it


def main() -> None:
    run = Path(sys.argv[1])
    saved = run_overrides(run)
    conf = compose("config", [*saved, "count.workers=1", *sys.argv[2:]])
    capture = load_stage(conf)
    cloud = saved_cloud(run, capture)

    splits = []  # (k, whether the views chose it) per searched cluster, in the counter's order
    split_clusters = cascade.split_clusters

    def recording(jobs, *args, **kwargs):
        out = split_clusters(jobs, *args, **kwargs)
        splits.extend((split.k, split.by_views) for split in out)
        return out

    cascade.split_clusters = recording
    res = count_stage(cloud, capture, conf, known_size(conf, capture))
    cascade.split_clusters = split_clusters
    h = evaluate_stage(res, capture, conf)["hungarian"]
    truth = capture.truth
    found = explain(res.centres, truth, h["gate"], cloud.points, res.labels, [c.k for c in res.clusters],
                    capture.roi.contains)
    print(f"F1 {h['f1']:.3f}  P {h['precision']:.3f}  R {h['recall']:.3f}  count {res.count}  {found.counts()}")

    is_truth = truth.on_tree & truth.in_roi
    centres, radii, ids = truth.centres[is_truth], truth.radii[is_truth].max(1), np.asarray(truth.ids)[is_truth]
    tree = cKDTree(centres)
    dist, nearest = tree.query(cloud.points)
    on_fruit = np.where(dist <= OFF_FRUIT_RADII * radii[nearest], nearest, -1)  # per point: its fruit row or -1
    owner = np.repeat(np.arange(len(res.clusters)), [c.k for c in res.clusters])  # prediction -> cluster
    matched = set(match_map(res.centres, truth, h["gate"]).values())
    miss = {m["id"]: m["cause"] for m in found.missed}

    kinds, singles = Counter(), []
    for f in found.false:
        c = res.clusters[owner[f["index"]]]
        kinds[(f["cause"], c.kind)] += 1
        if c.k == 1:
            points = on_fruit[res.labels == owner[f["index"]]]
            d, j = tree.query(res.centres[f["index"]])
            fate = "matched" if ids[j] in matched else miss.get(int(ids[j]), "?")
            singles.append(((points < 0).mean(), fate, d / radii[j], c.n_points, c.volume / res.params.template_volume))
    print("false positives by (cause, cluster kind):", dict(sorted(kinds.items())))
    if singles:
        off, fates, d, n, vol = zip(*singles)
        print(f"false singles: {len(singles)}, median share of points off every fruit {np.median(off):.2f}, "
              f"median {np.median(n):.0f} points and {np.median(vol):.2f} template volumes; nearest truth fruit "
              f"{dict(Counter(fates))}, median {np.median(d):.2f} of its radii away")

    searched = [j for j, c in enumerate(res.clusters) if not np.isnan(c.score)]
    decided = Counter()
    for j, (k, by_views) in zip(searched, splits):
        points = on_fruit[res.labels == j]
        held = Counter(points[points >= 0].tolist())
        excess = k - sum(n >= FRUIT_SHARE * len(points) for n in held.values())
        who = "views" if by_views else "shape"
        side = "over" if excess > 0 else "under" if excess < 0 else "exact"
        decided[(who, side, "clusters")] += 1
        decided[(who, side, "fruit")] += abs(excess)
    print("split searches by (chooser, k against truth, clusters | fruit off):", dict(sorted(decided.items())))


if __name__ == "__main__":
    main()
