import dataclasses

import numpy as np
import torch

from fruitsplat.backends.nerf import NerfBackend
from fruitsplat.backends.relevance import fruit_pixel_radius, fruit_relevance
from fruitsplat.backends.splat import SplatBackend
from scenes import small_capture
from test_nerf import TINY as NERF_TINY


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
