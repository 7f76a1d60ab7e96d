"""SceneParams + seed -> a triangle soup of one fruit tree (trunk, branches, leaves, fruit), ground and distractors.

Every triangle carries an albedo, a label (ground / wood / leaf / fruit) and a fruit instance id, so
the renderer can produce colour, exact fruit masks and instance images from one ray cast. Each part
draws from its own random stream, so e.g. more leaves do not move the fruit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fruitsplat.capture import ROI
from fruitsplat.shapes import pear_width
from fruitsplat.synth.config import FruitShape, SceneParams

GROUND, WOOD, LEAF, FRUIT = 0, 1, 2, 3
MAIN_TREE, NEIGHBOUR_TREE = 0, 1
# Independent random streams per part (SeedSequence spawn keys).
STREAM_WOOD, STREAM_FRUIT, STREAM_LEAVES, STREAM_FALLEN, STREAM_NEIGHBOUR, STREAM_COLOUR = range(6)
FRUIT_LAT, FRUIT_LON = 9, 14  # fruit mesh resolution
WOOD_SIDES = 8
FRUIT_INNER_RADIUS = 0.35  # fruit centres lie between this share of the crown radius and its surface
LEAF_INNER_RADIUS = 0.55  # foliage is densest in the outer shell of the crown
LEAF_SIZE_SPREAD = 0.25  # relative standard deviation of the leaf length
MAX_TILT_DEG = 30.0  # fruit hang roughly vertically: the long axis leans at most this far from straight down
ROI_MARGIN = 0.1  # metres added around the crown for the region of interest written to scene.json
SUB_BRANCHES = 2  # side branches per main branch: enough wood for occlusion, few enough to keep the mesh small
FALLEN_SPREAD = 1.3  # fallen fruit scatter within this many crown radii of the trunk
NEIGHBOUR_DISTANCE = 5.0  # the neighbouring tree stands this many crown radii away: outside the ROI, in the views
GROUND_SIZE = 80.0  # metres, the ground square's side: it reaches far beyond the trees into every view


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64, metres
    triangles: np.ndarray  # (T, 3) int32
    albedo: np.ndarray  # (T, 3) float32 in [0, 1]
    label: np.ndarray  # (T,) int8: GROUND | WOOD | LEAF | FRUIT
    instance: np.ndarray  # (T,) int32 fruit id, -1 for everything else

    @staticmethod
    def concat(parts: list["Mesh"]) -> "Mesh":
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]).astype(np.int32),
            np.concatenate([p.albedo for p in parts]).astype(np.float32),
            np.concatenate([p.label for p in parts]).astype(np.int8),
            np.concatenate([p.instance for p in parts]).astype(np.int32),
        )


@dataclass
class Fruit:
    """K fruit of the scene, on the tree, fallen or on the neighbour tree."""

    centres: np.ndarray  # (K, 3)
    radii: np.ndarray  # (K, 3) semi-axes in the fruit's own frame (z = long axis)
    rotations: np.ndarray  # (K, 3, 3) fruit frame -> world
    on_tree: np.ndarray  # (K,) bool: False for fallen fruit
    tree: np.ndarray  # (K,) int: MAIN_TREE or NEIGHBOUR_TREE
    colours: np.ndarray  # (K, 3) RGB

    def __len__(self) -> int:
        return len(self.centres)


@dataclass
class Scene:
    mesh: Mesh
    fruit: Fruit
    roi: ROI
    crown_centre: np.ndarray  # (3,)
    crown_radii: np.ndarray  # (3,)
    wood_segments: np.ndarray  # (S, 2, 3) axis end points of the main tree's trunk and branches
    wood_radii: np.ndarray  # (S,) largest radius of each segment
    params: SceneParams
    trunks: np.ndarray | None = None  # (T, 3) trunk bases of a row's trees, in tree-id order; None for one tree


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """(..., 3) hue in [0, 1), saturation, value -> RGB in [0, 1]."""
    hsv = np.asarray(hsv, dtype=np.float32)
    h = np.mod(hsv[..., 0], 1.0) * 360.0
    flat = np.stack([h, np.clip(hsv[..., 1], 0, 1), np.clip(hsv[..., 2], 0, 1)], -1).reshape(-1, 1, 3)
    return cv2.cvtColor(flat, cv2.COLOR_HSV2RGB).reshape(hsv.shape)


def _random_colours(rng: np.random.Generator, mean, spread, n: int) -> np.ndarray:
    return hsv_to_rgb(np.asarray(mean) + rng.normal(size=(n, 3)) * np.asarray(spread))


def _jitter(rng: np.random.Generator, colours: np.ndarray, amount: float) -> np.ndarray:
    """Per-triangle brightness and tint jitter: texture for SfM and for the eye."""
    scale = 1.0 + amount * rng.normal(size=(len(colours), 1)) + 0.3 * amount * rng.normal(size=colours.shape)
    return np.clip(colours * scale, 0.0, 1.0)


def _frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose z column is `axis`."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def tapered_cylinder(p0: np.ndarray, p1: np.ndarray, r0: float, r1: float, sides: int = WOOD_SIDES):
    """Open tube from p0 (radius r0) to p1 (radius r1): vertices (2*sides, 3), triangles (2*sides, 3)."""
    frame = _frame_from_axis(p1 - p0)
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(sides)], 1) @ frame.T
    verts = np.concatenate([p0 + r0 * ring, p1 + r1 * ring])
    i = np.arange(sides)
    j = (i + 1) % sides
    tris = np.concatenate([np.stack([i, j, i + sides], 1), np.stack([j, j + sides, i + sides], 1)])
    return verts, tris


def fruit_surface(shape: FruitShape, n_lat: int = FRUIT_LAT, n_lon: int = FRUIT_LON):
    """Unit fruit (semi-axes 1) as a closed lat-long mesh: vertices (V, 3), triangles (T, 3).

    A pear is a surface of revolution whose width shrinks toward the top (the neck)."""
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]  # polar angle from the bottom pole
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    z = -np.cos(theta)
    width = np.sin(theta)
    if shape == FruitShape.pear:
        width = width * pear_width(z)
    ring = np.stack([np.cos(phi), np.sin(phi)], 1)
    verts = [np.array([[0.0, 0.0, -1.0]])]
    for w, zz in zip(width, z):
        verts.append(np.column_stack([w * ring, np.full(n_lon, zz)]))
    verts.append(np.array([[0.0, 0.0, 1.0]]))
    verts = np.concatenate(verts)
    top = len(verts) - 1
    tris = []
    k = np.arange(n_lon)
    k1 = (k + 1) % n_lon
    tris.append(np.stack([np.zeros(n_lon, int), 1 + k1, 1 + k], 1))
    for row in range(len(theta) - 1):
        a, b = 1 + row * n_lon, 1 + (row + 1) * n_lon
        tris.append(np.stack([a + k, a + k1, b + k], 1))
        tris.append(np.stack([a + k1, b + k1, b + k], 1))
    last = 1 + (len(theta) - 1) * n_lon
    tris.append(np.stack([last + k, last + k1, np.full(n_lon, top)], 1))
    return verts, np.concatenate(tris)


def _point_segment_distance(points: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """(M, 3) points, (S, 2, 3) segments -> (M, S) distances."""
    a, b = seg[:, 0], seg[:, 1]
    ab = b - a
    t = np.clip(np.einsum("msk,sk->ms", points[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1)


def _in_crown_shell(rng: np.random.Generator, n: int, centre, radii, inner: float) -> np.ndarray:
    """n points uniform in volume between `inner` and 1 of the crown ellipsoid."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rho = np.cbrt(inner**3 + rng.random(n) * (1 - inner**3))
    return centre + d * rho[:, None] * radii


def _grow_wood(rng: np.random.Generator, p: SceneParams, base: np.ndarray, crown_centre, crown_radii):
    """Trunk and branches as tapered cylinders: (segments (S, 2, 3), r0 (S,), r1 (S,))."""
    t = p.tree
    top = base + [0, 0, crown_centre[2] - base[2]]
    segs, r0s, r1s = [(base, top)], [t.trunk_radius], [t.trunk_radius * 0.6]
    azimuths = np.linspace(0, 2 * np.pi, t.branches, endpoint=False) + rng.uniform(0, 2 * np.pi)
    for az in azimuths + rng.normal(0, 0.25, t.branches):
        start_h = rng.uniform(t.trunk_height, crown_centre[2])
        start = base + [0, 0, start_h - base[2]]
        elev = rng.uniform(np.radians(20), np.radians(55))
        direction = np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
        # length that ends the branch at ~80% of the crown along its direction
        length = 0.8 / np.linalg.norm(direction / crown_radii) * rng.uniform(0.8, 1.0)
        end = start + direction * length
        segs.append((start, end))
        r0s.append(t.branch_radius)
        r1s.append(t.branch_radius * 0.35)
        for _ in range(SUB_BRANCHES):
            f = rng.uniform(0.35, 0.75)
            s0 = start + f * (end - start)
            d2 = direction + rng.normal(0, 0.6, 3)
            d2 /= np.linalg.norm(d2)
            segs.append((s0, s0 + d2 * length * (1 - f) * rng.uniform(0.5, 0.9)))
            r0s.append(t.branch_radius * 0.5)
            r1s.append(t.branch_radius * 0.2)
    return np.array(segs), np.array(r0s), np.array(r1s)


def _wood_mesh(rng, segs, r0s, r1s) -> Mesh:
    verts, tris = [], []
    offset = 0
    for (a, b), r0, r1 in zip(segs, r0s, r1s):
        v, t = tapered_cylinder(a, b, r0, r1)
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    tris = np.concatenate(tris)
    bark = _jitter(rng, np.tile(hsv_to_rgb([0.07, 0.45, 0.32]), (len(tris), 1)), 0.15)
    return Mesh(np.concatenate(verts), tris, bark, np.full(len(tris), WOOD), np.full(len(tris), -1))


def _sample_sizes(rng, fp, n: int) -> np.ndarray:
    """(n, 3) semi-axes: nominal radius * axes, with per-fruit spread (clipped to +-2.5 std)."""
    scale = np.clip(1 + fp.radius_spread * rng.normal(size=n), 1 - 2.5 * fp.radius_spread, 1 + 2.5 * fp.radius_spread)
    return fp.radius * scale[:, None] * np.asarray(fp.axes)[None]


def _hanging_rotations(rng, n: int, max_tilt_deg: float) -> np.ndarray:
    rots = np.empty((n, 3, 3))
    for k in range(n):
        tilt = np.radians(max_tilt_deg) * np.sqrt(rng.random())
        az = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        spin = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(spin), np.sin(spin)
        rots[k] = _frame_from_axis(axis) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return rots


def _place_on_tree(rng, p: SceneParams, n: int, crown_centre, crown_radii, segs, seg_radii, taken=None):
    """Non-overlapping fruit in the crown, a share of them grown in touching clusters.

    Overlap is tested on bounding spheres, and touching fruit are placed at exactly the sum of
    their bounding radii, so no two meshes intersect. `taken`: (centres (J, 3), bounding radii (J,)) of fruit
    other trees grew where the crowns interleave. Returns centres (K, 3), semi-axes (K, 3).
    """
    fp = p.fruit
    sizes = _sample_sizes(rng, fp, n)
    bound = sizes.max(1)
    centres = np.empty((0, 3))
    placed_bound = np.empty(0)
    order = []
    others, others_bound = taken if taken is not None else (np.empty((0, 3)), np.empty(0))

    def fits(c: np.ndarray, r: float) -> bool:
        if len(centres) and np.any(np.linalg.norm(centres - c, axis=1) < placed_bound + r - 1e-9):
            return False
        if len(others) and np.any(np.linalg.norm(others - c, axis=1) < others_bound + r - 1e-9):
            return False
        if np.any(_point_segment_distance(c[None], segs)[0] < seg_radii + r):
            return False
        return bool(np.linalg.norm((c - crown_centre) / crown_radii) <= 1.0)

    k, attempts = 0, 0
    while k < n and attempts < 200 * n:
        attempts += 1
        c = _in_crown_shell(rng, 1, crown_centre, crown_radii, FRUIT_INNER_RADIUS)[0]
        if not fits(c, bound[k]):
            continue
        centres = np.vstack([centres, c])
        placed_bound = np.append(placed_bound, bound[k])
        order.append(k)
        k += 1
        if rng.random() < fp.cluster_fraction and k < n:
            # a cluster: each new fruit touches a random earlier member of the cluster
            members = [len(centres) - 1]
            for _ in range(rng.integers(1, max(2, fp.max_cluster))):
                if k >= n:
                    break
                for _try in range(20):
                    anchor = members[rng.integers(len(members))]
                    d = rng.normal(size=3)
                    d[2] *= 0.5  # clusters spread sideways more than up and down
                    d /= np.linalg.norm(d)
                    c2 = centres[anchor] + d * (placed_bound[anchor] + bound[k])
                    if fits(c2, bound[k]):
                        centres = np.vstack([centres, c2])
                        placed_bound = np.append(placed_bound, bound[k])
                        order.append(k)
                        members.append(len(centres) - 1)
                        k += 1
                        break
    if k < n:
        raise ValueError(
            f"scene: could only place {k} of {n} fruit in the crown without overlaps; "
            "lower scene.fruit.count or enlarge scene.tree.crown_radii"
        )
    return centres, sizes[np.asarray(order)]


def _place_fallen(rng, p: SceneParams, n: int, trunk_xy: np.ndarray, crown_radius: float):
    fp = p.fruit
    sizes = _sample_sizes(rng, fp, n)
    bound = sizes.max(1)
    centres, rots = [], []
    for k in range(n):
        for _try in range(200):
            rot = _frame_from_axis(rng.normal(size=3))  # lying in any direction
            # lift so the lowest point of the fruit's bounding ellipsoid touches the ground
            h = np.sqrt(((sizes[k] * rot[2]) ** 2).sum())
            r = FALLEN_SPREAD * crown_radius * np.sqrt(rng.random())
            a = rng.uniform(0, 2 * np.pi)
            c = np.array([trunk_xy[0] + r * np.cos(a), trunk_xy[1] + r * np.sin(a), h])
            if np.hypot(*(c[:2] - trunk_xy)) < p.tree.trunk_radius + bound[k]:
                continue
            if centres and np.any(np.linalg.norm(np.array(centres) - c, axis=1) < bound[np.arange(len(centres))] + bound[k]):
                continue
            centres.append(c)
            rots.append(rot)
            break
    m = len(centres)
    return np.array(centres).reshape(m, 3), sizes[:m], np.array(rots).reshape(m, 3, 3)


def _fruit_mesh(fruit: Fruit, shape: FruitShape, rng: np.random.Generator, first_id: int = 0) -> Mesh:
    unit_v, unit_t = fruit_surface(shape)
    verts = (unit_v[None] * fruit.radii[:, None]) @ fruit.rotations.transpose(0, 2, 1) + fruit.centres[:, None]
    k = len(fruit)
    tris = (unit_t[None] + (np.arange(k) * len(unit_v))[:, None, None]).reshape(-1, 3)
    colours = np.repeat(fruit.colours, len(unit_t), axis=0)
    return Mesh(verts.reshape(-1, 3), tris, _jitter(rng, colours, 0.06),
                np.full(len(tris), FRUIT), np.repeat(np.arange(k) + first_id, len(unit_t)))


def _leaf_mesh(rng, p: SceneParams, n: int, crown_centre, crown_radii, fruit_centres, fruit_bound) -> Mesh:
    """Diamond-shaped leaves in the crown's outer shell, none piercing a fruit."""
    from scipy.spatial import cKDTree

    lp = p.leaves
    centres = _in_crown_shell(rng, int(n * 1.3) + 10, crown_centre, crown_radii * 1.05, LEAF_INNER_RADIUS)
    sizes = lp.size * np.clip(1 + LEAF_SIZE_SPREAD * rng.normal(size=len(centres)), 0.4, 2.0)
    if len(fruit_centres):
        dist, idx = cKDTree(fruit_centres).query(centres)
        keep = dist > fruit_bound[idx] + 0.5 * sizes
        centres, sizes = centres[keep], sizes[keep]
    centres, sizes = centres[:n], sizes[:n]
    m = len(centres)
    normal = rng.normal(size=(m, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    along = np.cross(normal, rng.normal(size=(m, 3)))
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    across = np.cross(normal, along)
    half_l, half_w = 0.5 * sizes[:, None], 0.22 * sizes[:, None]
    verts = np.stack([centres - half_l * along, centres - half_w * across,
                      centres + half_l * along, centres + half_w * across], 1).reshape(-1, 3)
    base = np.arange(m)[:, None] * 4
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], 1).reshape(-1, 3)
    colours = np.repeat(_random_colours(rng, lp.colour_hsv, lp.colour_spread, m), 2, axis=0)
    return Mesh(verts, tris, _jitter(rng, colours, 0.08), np.full(len(tris), LEAF), np.full(len(tris), -1))


def _tree(p: SceneParams, rngs: dict, origin: np.ndarray, n_fruit: int, n_leaves: int):
    """One tree at `origin`: (wood mesh, fruit centres, semi-axes, rotations, leaf mesh builder args)."""
    t = p.tree
    crown_centre = origin + [0, 0, t.crown_centre_height]
    crown_radii = np.asarray(t.crown_radii, dtype=np.float64)
    segs, r0s, r1s = _grow_wood(rngs[STREAM_WOOD], p, origin, crown_centre, crown_radii)
    wood = _wood_mesh(rngs[STREAM_WOOD], segs, r0s, r1s)
    centres, sizes = _place_on_tree(rngs[STREAM_FRUIT], p, n_fruit, crown_centre, crown_radii, segs, np.maximum(r0s, r1s))
    rots = _hanging_rotations(rngs[STREAM_FRUIT], len(centres), MAX_TILT_DEG)
    leaves = _leaf_mesh(rngs[STREAM_LEAVES], p, n_leaves, crown_centre, crown_radii, centres, sizes.max(1))
    return wood, leaves, centres, sizes, rots, crown_centre, crown_radii, segs, np.maximum(r0s, r1s)


def _streams(seed: int, tree: int) -> dict:
    seq = np.random.SeedSequence([seed, tree])
    return {k: np.random.default_rng(s) for k, s in enumerate(seq.spawn(6))}


def ground_mesh(size: float) -> Mesh:
    half = size / 2
    return Mesh(np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float),
                np.array([[0, 1, 2], [0, 2, 3]]), np.full((2, 3), 0.4, np.float32),
                np.full(2, GROUND), np.full(2, -1))


def build_scene(p: SceneParams) -> Scene:
    """The full scene of one free-standing tree for one preset and seed (a hedgerow: synth.row.build_row)."""
    main = _streams(p.seed, MAIN_TREE)
    wood, leaves, centres, sizes, rots, crown_c, crown_r, segs, seg_r = _tree(
        p, main, np.zeros(3), p.fruit.count, p.leaves.count)
    n_fallen = int(round(p.distractors.fallen_fraction * p.fruit.count))
    f_centres, f_sizes, f_rots = _place_fallen(main[STREAM_FALLEN], p, n_fallen, np.zeros(2), float(crown_r[:2].max()))

    parts_c, parts_s, parts_r = [centres, f_centres], [sizes, f_sizes], [rots, f_rots]
    on_tree = [np.ones(len(centres), bool), np.zeros(len(f_centres), bool)]
    tree = [np.zeros(len(centres), int), np.zeros(len(f_centres), int)]
    meshes = [wood, leaves]
    if p.distractors.neighbour:
        nb = _streams(p.seed, NEIGHBOUR_TREE)
        az = nb[STREAM_NEIGHBOUR].uniform(0, 2 * np.pi)
        origin = NEIGHBOUR_DISTANCE * float(crown_r[:2].max()) * np.array([np.cos(az), np.sin(az), 0.0])
        n_nb = int(round(p.distractors.neighbour_fruit_fraction * p.fruit.count))
        nb_wood, nb_leaves, nb_c, nb_s, nb_r, *_ = _tree(p, nb, origin, n_nb, int(p.leaves.count * 0.6))
        meshes += [nb_wood, nb_leaves]
        parts_c.append(nb_c), parts_s.append(nb_s), parts_r.append(nb_r)
        on_tree.append(np.ones(len(nb_c), bool)), tree.append(np.ones(len(nb_c), int))

    all_c = np.concatenate(parts_c)
    colours = _random_colours(main[STREAM_COLOUR], p.fruit.colour_hsv, p.fruit.colour_spread, len(all_c))
    fruit = Fruit(all_c, np.concatenate(parts_s), np.concatenate(parts_r), np.concatenate(on_tree),
                  np.concatenate(tree), colours)
    meshes.append(_fruit_mesh(fruit, FruitShape(p.fruit.shape), main[STREAM_COLOUR]))
    meshes.append(ground_mesh(GROUND_SIZE))

    m = ROI_MARGIN
    roi = ROI(tuple(crown_c - crown_r - m), tuple(crown_c + crown_r + m))
    return Scene(Mesh.concat(meshes), fruit, roi, crown_c, crown_r, segs, seg_r, p)
