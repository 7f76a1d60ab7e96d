"""How much of each counted cluster its own views see as fruit, and what pruning the least-seen would do to F1.

    python experiments/diagnose_view_support.py RUN_DIR [RUN_DIR ...] [--fractions 0.2 0.25 0.3 0.35] [--sample 200]

A run folder of a synthetic scene (it needs the views' instance maps and the truth). Each cluster's points (up to
--sample of them) are projected into every view; a (point, view) pair counts where the point is in view and
nothing of the fruit cloud lies more than two voxels in front of it there (`count.instances.fruit_shares`, the
visibility rule of the split's instance evidence, without its minimum fruit size in pixels), and it shows fruit
where its pixel's instance id is not 0. Leaves are not in the cloud, so part of every fruit is hidden and no share
is 1. Prints, per run, the median share of matched and unmatched single clusters, and the F1 after pruning every
cluster whose share is under each fraction of the median share of the cloud's single clusters (its matched fruit
lost, its false ones gone).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from fruitsplat.config import compose
from fruitsplat.count.cascade import DEPTH_TOLERANCE_VOXELS
from fruitsplat.count.instances import fruit_shares
from fruitsplat.evaluate import match_map
from fruitsplat.pipeline import count_stage, evaluate_stage, instance_views, known_size, load_stage
from saved_run import run_overrides, saved_cloud  # this folder, first on the path of a script


def diagnose(run: Path, fractions: list[float], sample: int) -> None:
    saved = run_overrides(run)
    conf = compose("config", [*saved, "count.workers=1"])
    capture = load_stage(conf)
    cloud = saved_cloud(run, capture)
    res = count_stage(cloud, capture, conf, known_size(conf, capture))
    gate = evaluate_stage(res, capture, conf)["hungarian"]["gate"]
    owner = np.repeat(np.arange(len(res.clusters)), [c.k for c in res.clusters])
    matched = Counter(owner[list(match_map(res.centres, capture.truth, gate))])
    counted = [j for j, c in enumerate(res.clusters) if c.k >= 1]
    share = fruit_shares(instance_views(capture, conf.count), cloud.points,
                         [cloud.points[res.labels == j] for j in counted], DEPTH_TOLERANCE_VOXELS * res.params.voxel,
                         sample)
    k = np.array([res.clusters[j].k for j in counted])
    hits = np.array([matched.get(j, 0) for j in counted])
    single = k == 1
    truth = int((capture.truth.on_tree & capture.truth.in_roi).sum())
    tp, fp = int(hits.sum()), int(len(res.centres) - hits.sum())

    def f1(tp: int, fp: int) -> float:
        return 2 * tp / (2 * tp + fp + truth - tp)

    reference = float(np.median(share[single]))
    print(f"{run.name}: F1 {f1(tp, fp):.4f}; single clusters' share seen as fruit: median {reference:.3f}, matched "
          f"{np.median(share[single & (hits > 0)]):.3f}, unmatched "
          f"{np.median(share[single & (hits == 0)]) if (single & (hits == 0)).any() else float('nan'):.3f}")
    for fraction in fractions:
        cut = share < fraction * reference
        lost, gone = int(hits[cut].sum()), int((k[cut] - hits[cut]).sum())
        print(f"  prune under {fraction:.2f} x median: {int(cut.sum())} clusters, {lost} matched lost, {gone} false "
              f"gone -> F1 {f1(tp - lost, fp - gone):.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--fractions", nargs="+", type=float, default=[0.2, 0.25, 0.3, 0.35])
    parser.add_argument("--sample", type=int, default=200)
    args = parser.parse_args()
    for run in args.runs:
        diagnose(run, args.fractions, args.sample)


if __name__ == "__main__":
    main()
