"""SceneParams with `row.trees` > 0 -> a Scene of a hedgerow: trees along x whose crowns touch and interleave,
trunks, posts and a wire, fallen fruit, and neighbouring rows seen behind it.

Tree k stands at trunks[k]; its fruit carry tree id k, wherever the interleaving crowns put them. What a grower
is told about tree k, and what the per-tree scores compare with, is the fruit whose centre lies in its cell:
halfway to the neighbouring trunks (`true_cells`). Per-tree variation (trunk position, crown size, fruit count)
comes from the seed; each tree and each part draws from its own random stream.
"""

from __future__ import annotations

import numpy as np

from fruitsplat.capture import ROI
from fruitsplat.synth.config import FruitShape, SceneParams
from fruitsplat.synth.scene import (GROUND_SIZE, MAX_TILT_DEG, ROI_MARGIN, STREAM_COLOUR, STREAM_FALLEN, STREAM_FRUIT, STREAM_LEAVES, STREAM_WOOD,
                                    WOOD, Fruit, Mesh, Scene, _fruit_mesh, _grow_wood, _hanging_rotations,
                                    _jitter, _leaf_mesh, _place_fallen, _wood_mesh, _place_on_tree, _random_colours, _streams,
                                    ground_mesh, hsv_to_rgb, tapered_cylinder)

NEIGHBOUR = -1  # tree id of fruit on the neighbouring rows
LAYOUT_STREAM = 999  # the row's own stream (trunk positions, sizes, counts), apart from every tree's
NEIGHBOUR_STREAM = 1000  # neighbouring-row trees draw from streams 1000, 1001, ...
NEIGHBOUR_LEAVES = 0.6  # neighbouring rows are drawn with fewer leaves: only their near side is ever seen
POST_RADIUS, WIRE_RADIUS = 0.05, 0.004  # metres: a wooden post, a trellis wire


def true_cells(trunks: np.ndarray, spacing: float) -> np.ndarray:
    """(T, 3) trunk bases along x -> (T, 2) [lo, hi) x-extent of each tree's cell: halfway to the neighbouring
    trunks; the end cells reach a spacing out, past the end crowns (a crown is narrower than a spacing is long)."""
    x = np.sort(trunks[:, 0])
    mid = (x[1:] + x[:-1]) / 2
    return np.stack([np.r_[x[0] - spacing, mid], np.r_[mid, x[-1] + spacing]], 1)


def _row_layout(p: SceneParams):
    """Trunk bases (T, 3), crown radii (T, 3) and fruit counts (T,) of the row's trees."""
    r = p.row
    rng = _streams(p.seed, LAYOUT_STREAM)[0]
    n = r.trees
    x = (np.arange(n) - (n - 1) / 2) * r.spacing + rng.uniform(-1, 1, n) * r.jitter * r.spacing / 2
    trunks = np.column_stack([x, np.zeros(n), np.zeros(n)])
    radii = np.asarray(p.tree.crown_radii, float)[None] * (1 + r.jitter * rng.uniform(-1, 1, (n, 3)))
    counts = np.rint(p.fruit.count * (1 + r.jitter * 2 * rng.uniform(-1, 1, n))).astype(int)
    return trunks, radii, np.maximum(counts, 0)


def _posts_and_wire(p: SceneParams, trunks: np.ndarray):
    """Wood segments (S, 2, 3) and radii (S,) of an anchor post a spacing beyond each end tree and the wire between
    them."""
    x0, x1 = trunks[0, 0] - p.row.spacing, trunks[-1, 0] + p.row.spacing
    top = p.tree.crown_centre_height + 0.3
    wire_z = p.tree.trunk_height + 0.3
    segs = np.array([[[x0, 0, 0], [x0, 0, top]], [[x1, 0, 0], [x1, 0, top]], [[x0, 0, wire_z], [x1, 0, wire_z]]])
    return segs, np.array([POST_RADIUS, POST_RADIUS, WIRE_RADIUS])


def _tube_mesh(rng, segs: np.ndarray, radii: np.ndarray, hsv) -> Mesh:
    verts, tris, offset = [], [], 0
    for (a, b), r in zip(segs, radii):
        v, t = tapered_cylinder(a, b, r, r)
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    tris = np.concatenate(tris)
    colour = _jitter(rng, np.tile(hsv_to_rgb(hsv), (len(tris), 1)), 0.1)
    return Mesh(np.concatenate(verts), tris, colour, np.full(len(tris), WOOD), np.full(len(tris), -1))


def build_row(p: SceneParams) -> Scene:
    """The hedgerow of `p.row.trees` trees of the preset, the posts and wire, and the neighbouring rows."""
    trunks, crown_radii, counts = _row_layout(p)
    heights = trunks + [0, 0, p.tree.crown_centre_height]
    trees = [(k, trunks[k], heights[k], crown_radii[k], counts[k], p.leaves.count, _streams(p.seed, k))
             for k in range(len(trunks))]
    if p.row.neighbour_rows > 0:
        n_fruit = int(round(p.distractors.neighbour_fruit_fraction * p.fruit.count))
        for side, y in enumerate((-p.row.neighbour_rows, p.row.neighbour_rows)):
            for j, base in enumerate(trunks + [p.row.spacing / 2, y, 0]):
                streams = _streams(p.seed, NEIGHBOUR_STREAM + side * len(trunks) + j)
                trees.append((NEIGHBOUR, base, base + [0, 0, p.tree.crown_centre_height], crown_radii[j], n_fruit,
                              int(p.leaves.count * NEIGHBOUR_LEAVES), streams))

    # all wood first, so no fruit grows through a neighbour's branch; all fruit next, so none overlaps another
    # tree's where the crowns interleave; leaves last, clear of every fruit
    wood = [_grow_wood(s[STREAM_WOOD], p, base, c, r) for _, base, c, r, _, _, s in trees]
    meshes = [_wood_mesh(s[STREAM_WOOD], *w) for w, (*_, s) in zip(wood, trees)]
    post_segs, post_radii = _posts_and_wire(p, trunks) if p.row.posts else (np.empty((0, 2, 3)), np.empty(0))
    if p.row.posts:
        meshes.append(_tube_mesh(_streams(p.seed, LAYOUT_STREAM)[1], post_segs, post_radii, [0.08, 0.35, 0.45]))
    all_segs = np.concatenate([w[0] for w in wood] + [post_segs])
    all_seg_r = np.concatenate([np.maximum(w[1], w[2]) for w in wood] + [post_radii])

    parts = []  # per tree: centres, semi-axes, rotations, on_tree, tree id
    taken_c, taken_b = np.empty((0, 3)), np.empty(0)
    for tree_id, base, centre, radii, n_fruit, _, s in trees:
        c, size = _place_on_tree(s[STREAM_FRUIT], p, int(n_fruit), centre, radii, all_segs, all_seg_r,
                                 taken=(taken_c, taken_b))
        rot = _hanging_rotations(s[STREAM_FRUIT], len(c), MAX_TILT_DEG)
        taken_c, taken_b = np.vstack([taken_c, c]), np.r_[taken_b, size.max(1)]
        parts.append((c, size, rot, np.ones(len(c), bool), np.full(len(c), tree_id)))
        if tree_id != NEIGHBOUR:
            n_fallen = int(round(p.distractors.fallen_fraction * n_fruit))
            fc, fs, fr = _place_fallen(s[STREAM_FALLEN], p, n_fallen, base[:2], float(radii[:2].max()))
            parts.append((fc, fs, fr, np.zeros(len(fc), bool), np.full(len(fc), tree_id)))
    for tree_id, base, centre, radii, _, n_leaves, s in trees:
        meshes.append(_leaf_mesh(s[STREAM_LEAVES], p, n_leaves, centre, radii, taken_c, taken_b))

    colour_rng = _streams(p.seed, LAYOUT_STREAM)[STREAM_COLOUR]
    centres = np.concatenate([q[0] for q in parts])
    fruit = Fruit(centres, np.concatenate([q[1] for q in parts]), np.concatenate([q[2] for q in parts]),
                  np.concatenate([q[3] for q in parts]), np.concatenate([q[4] for q in parts]),
                  _random_colours(colour_rng, p.fruit.colour_hsv, p.fruit.colour_spread, len(centres)))
    meshes.append(_fruit_mesh(fruit, FruitShape(p.fruit.shape), colour_rng))
    meshes.append(ground_mesh(GROUND_SIZE))

    row_crowns = heights[:, None] + np.array([-1, 1])[:, None] * crown_radii[:, None]  # (T, 2, 3)
    lo, hi = row_crowns[:, 0].min(0) - ROI_MARGIN, row_crowns[:, 1].max(0) + ROI_MARGIN
    roi = ROI(tuple(lo), tuple(hi))
    mid = np.r_[((lo + hi) / 2)[:2], p.tree.crown_centre_height]
    half = (hi - lo) / 2 - ROI_MARGIN
    wood_segs = np.concatenate([w[0] for w in wood[: len(trunks)]])
    wood_r = np.concatenate([np.maximum(w[1], w[2]) for w in wood[: len(trunks)]])
    return Scene(Mesh.concat(meshes), fruit, roi, mid, half, wood_segs, wood_r, p, trunks=trunks)

