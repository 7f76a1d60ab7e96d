"""A count's clusters -> per-point labels and colours by cluster kind, for the run's PLY files and the recording."""

from __future__ import annotations

import numpy as np

from fruitsplat.cloud import FruitCloud
from fruitsplat.count.cascade import CountResult

CLUSTER_COLOURS = {"single": (0.2, 0.8, 0.2), "multi": (0.95, 0.6, 0.1), "merged": (0.2, 0.5, 1.0),
                   "pruned": (0.5, 0.5, 0.5)}
NOISE_COLOUR = (0.85, 0.1, 0.1)


def cluster_colours(cloud: FruitCloud, result: CountResult) -> tuple[np.ndarray, np.ndarray]:
    """Per-point cluster index (M,) (-1: removed) and colour by cluster kind (M, 3) in [0, 1]."""
    labels = result.labels if result.labels is not None else np.full(len(cloud), -1)
    colours = np.tile(np.asarray(NOISE_COLOUR, np.float32), (len(cloud), 1))
    for i, c in enumerate(result.clusters):
        colours[labels == i] = CLUSTER_COLOURS.get(c.kind, NOISE_COLOUR)
    return labels, colours
