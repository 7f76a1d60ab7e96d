import dataclasses

import numpy as np
import torch

from fruitsplat.backends.base import working_to_model
from fruitsplat.backends.nerf import NerfBackend
from fruitsplat.backends.relevance import (fruit_model_radius, fruit_pixel_radius, fruit_relevance, fruit_seed_points,
                                          fruit_view_share)
from fruitsplat.backends.splat import SplatBackend
from scenes import small_capture
from test_nerf import TINY as NERF_TINY

SMALL_FRUIT = np.array([[0.0, 0.0, 0.8], [0.25, 0.1, 0.7], [-0.2, 0.3, 0.9]])  # small_capture's fruit, radius 0.12


def disks(h: int, w: int, centres, radius: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return np.any([(u - cu) ** 2 + (v - cv) ** 2 <= radius**2 for cu, cv in centres], 0).astype(np.float32)


def test_pixel_radius_is_measured_from_the_blobs_and_ignores_slivers():
    masks = np.stack([disks(64, 64, [(16, 16), (45, 40)], 6.0), disks(64, 64, [(30, 30)], 6.0)])
    masks[0, 60, 2] = 1.0  # a one-pixel sliver of an occluded fruit
    assert abs(fruit_pixel_radius(masks) - 6.0) < 0.5
    assert fruit_pixel_radius(np.zeros((2, 16, 16), np.float32)) is None
    assert fruit_relevance(np.zeros((2, 16, 16), np.float32), 1.0) is None


def test_relevance_grows_the_masks_by_a_fruit_radius():
    masks = disks(80, 80, [(40, 40)], 8.0)[None]
    near = fruit_relevance(masks, 1.0)[0]
    assert near[disks(80, 80, [(40, 40)], 15.0) > 0].all()  # holds the disk grown by ~8 px ...
    assert near[40, 40 + 15] and not near[40, 40 + 18] and not near[5, 5]  # ... and not much more


def test_the_nerf_draws_its_share_of_rays_near_fruit():
    cap = small_capture(n_views=4, width=32, height=24)
    backend = NerfBackend(dataclasses.replace(NERF_TINY, rays_per_step=4000, fruit_share=0.5))
    backend.build(cap, torch.Generator().manual_seed(0))
    backend.prepare(cap)
    near = torch.zeros(len(backend.origins), dtype=torch.bool)
    near[backend.near_fruit] = True
    assert 0 < near.float().mean() < 0.4  # fruit are a small part of the views
    idx = backend._sample_rays(torch.Generator().manual_seed(1))
    assert len(idx) == 4000 and near[idx].float().mean() >= 0.5
    uniform = NerfBackend(dataclasses.replace(NERF_TINY, rays_per_step=4000, fruit_share=0.0))
    uniform.build(cap, torch.Generator().manual_seed(0))
    uniform.prepare(cap)
    assert abs(near[uniform._sample_rays(torch.Generator().manual_seed(1))].float().mean() - near.float().mean()) < 0.05


def test_the_splat_centres_its_share_of_crops_on_fruit():
    from fruitsplat.backends.splat.trainer import view_camera

    cap = small_capture(n_views=4, width=64, height=48)
    backend = SplatBackend()
    backend.cfg = dataclasses.replace(backend.cfg, fruit_share=0.5)
    masks = np.zeros((48, 64), np.float32)
    masks[40:44, 56:60] = 1  # one fruit in the bottom-right corner
    near = torch.from_numpy(fruit_relevance(masks[None], 1.0)[0])
    cam = view_camera(cap.cameras, 0, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    corners = [backend._crop_corner(cam, 16, 16, near, g) for _ in range(400)]
    holds = [bool(near[y:y + 16, x:x + 16].any()) for x, y in corners]
    assert all(0 <= x <= 48 and 0 <= y <= 32 for x, y in corners)
    assert np.mean(holds) >= 0.5  # at least the fruit share, where a uniform crop would hold it ~1 time in 12


def test_the_view_share_counts_the_views_whose_mask_shows_fruit_at_a_point():
    """A fruit centre of the small scene is fruit in most of the views, and erasing its mask in one view takes
    exactly that view's vote; a point of empty space off every fruit's line of sight is fruit in none, and one
    outside every image counts no view at all."""
    cap = small_capture(n_views=8, width=64, height=48)
    fruit = SMALL_FRUIT[:1]
    points = np.array([fruit[0], [0.9, -0.9, 0.05], [0.0, 0.0, 50.0]])
    share = fruit_view_share(cap.cameras, cap.masks, points)
    assert share[0] >= 6 / 8 and share[1] == 0 and share[2] == 0
    masks = cap.masks.copy()
    uv, _ = cap.cameras.project(0, fruit)
    u, v = int(uv[0, 0]), int(uv[0, 1])
    masks[0, v - 1:v + 2, u - 1:u + 2] = 0  # a leaf hides it in view 0
    assert fruit_view_share(cap.cameras, masks, points)[0] == share[0] - 1 / 8


def test_the_nerf_starts_solid_at_points_most_views_see_as_fruit():
    """With mask_init_share on and no SfM points, the density grid starts solid at the scene's fruit and nowhere
    far from them; off, it starts as fog everywhere."""
    cap = dataclasses.replace(small_capture(n_views=8, width=64, height=48), points=None)
    alphas = {}
    for share in (0.0, 0.5):
        backend = NerfBackend(dataclasses.replace(NERF_TINY, mask_init_share=share))
        backend.build(cap, torch.Generator().manual_seed(0))
        f = backend.nerf
        to_model = backend.to_model
        pts = torch.from_numpy(to_model.apply_points(np.vstack([SMALL_FRUIT, [[0.8, -0.8, 1.4]]]))).float()
        sigma = f.sigma(f.normalise(pts))
        alphas[share] = (1 - torch.exp(-sigma * f.sample_step)).detach().numpy()
    assert (alphas[0.0] < 0.05).all()
    assert (alphas[0.5][:3] > 0.3).all() and alphas[0.5][3] < 0.05


def test_a_whole_fruits_radius_in_scene_units_comes_from_the_masks_and_the_camera_distance():
    """Most blobs are fruit cut by leaves (radius 2.5 px here), a quarter whole ones (6 px): the estimate is the whole
    fruit's 6 px at the cameras' distance from the centre, in scene units."""
    cap = small_capture(n_views=8, width=64, height=48)
    masks = np.stack([disks(48, 64, [(14, 12), (40, 10), (52, 36), (20, 36)], 2.5) for _ in range(8)])
    masks = np.maximum(masks, disks(48, 64, [(34, 26)], 6.0)[None])
    distance = np.median(np.linalg.norm(cap.cameras.centres - cap.roi.centre, axis=1))
    r = fruit_model_radius(cap.cameras, masks, cap.roi.centre)
    assert abs(r - fruit_pixel_radius(masks[:, 18:35, 26:43]) * distance / cap.cameras.fx[0]) < 1e-9
    assert abs(r - 6.0 * distance / cap.cameras.fx[0]) < 0.1 * r
    assert fruit_pixel_radius(masks) < 3.0  # the median is a cut fruit's
    assert fruit_model_radius(cap.cameras, np.zeros_like(masks), cap.roi.centre) is None


def test_seed_points_lie_in_the_fruit_and_nowhere_far_from_them():
    cap = small_capture(n_views=8, width=64, height=48)
    seeds = fruit_seed_points(cap.cameras, cap.masks, cap.roi, 0.5, 0.06)
    to_fruit = np.linalg.norm(seeds[:, None] - SMALL_FRUIT[None], axis=-1)
    assert len(seeds) and (to_fruit.min(1) < 2.5 * 0.12).all()  # the visual hull's ghosts stay near the fruit
    assert (to_fruit.min(0) < 0.12).all()  # every fruit holds a seed
    assert len(fruit_seed_points(cap.cameras, cap.masks, cap.roi, 1.01, 0.06)) == 0


def test_a_seed_grid_too_fine_for_the_roi_is_coarsened_not_allocated(monkeypatch):
    import fruitsplat.backends.relevance as relevance

    monkeypatch.setattr(relevance, "SEED_GRID_MAX", 20_000)
    cap = small_capture(n_views=8, width=64, height=48)
    seeds = fruit_seed_points(cap.cameras, cap.masks, cap.roi, 0.5, 1e-6)  # 6e18 points at that step
    assert 0 < len(seeds) <= 20_000


def test_the_splat_starts_gaussians_in_fruit_that_sfm_found_no_points_on():
    """SfM points only on the ground: with mask_init_share on, Gaussians start inside every fruit; off, none does."""
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.full(500, 0.02)])
    cap = dataclasses.replace(small_capture(n_views=8, width=64, height=48), points=ground)
    nearest = {}
    for share in (0.0, 0.5):
        backend = SplatBackend()
        c = backend.cfg
        backend.cfg = dataclasses.replace(c, init=dataclasses.replace(c.init, n_box=1, mask_init_share=share))
        backend.build(cap, torch.Generator().manual_seed(0))
        to_working = working_to_model(backend.to_model, cap).inverse()
        means = to_working.apply_points(backend.gaussians.means.detach().double().numpy())
        nearest[share] = np.linalg.norm(means[:, None] - SMALL_FRUIT[None], axis=-1).min(0)
    assert (nearest[0.0] > 0.12).all() and (nearest[0.5] < 0.12).all()
