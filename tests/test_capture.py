import numpy as np
import pytest

from fruitsplat.capture import ROI, Cameras, estimate_roi, nearest_point_to_axes, select_views
from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity, check_rigid, look_at_c2w
from scenes import ring_cameras, small_capture


def test_ray_through_principal_point_is_forward_axis():
    cams = ring_cameras(4, 3.0, 1.5, (0, 0, 0.5), 64, 48)
    cams.cx[:] = 30.3  # off-centre principal point
    for i in range(len(cams)):
        o, d = cams.rays_at(i, np.array([cams.cx[i]]), np.array([cams.cy[i]]))
        np.testing.assert_allclose(o[0], cams.centres[i])
        np.testing.assert_allclose(d[0], cams.forward[i], atol=1e-12)


def test_rays_hit_projected_point():
    cams = ring_cameras(5, 3.0, 1.5, (0, 0, 0.5), 64, 48)
    point = np.array([[0.2, -0.1, 0.7]])
    for i in range(len(cams)):
        uv, depth = cams.project(i, point)
        assert depth[0] > 0
        o, d = cams.rays_at(i, uv[:, 0], uv[:, 1])
        t = (point - o) @ d[0]
        np.testing.assert_allclose(o[0] + t * d[0], point[0], atol=1e-9)


def test_pixels_are_the_pixels_rays_leave_from_and_only_inside_the_image_in_front():
    """A point one unit along the ray of pixel (u, v)'s centre falls in pixel (u, v), also on the last row and
    column; a point behind the camera, one past the right edge and one in the camera's plane fall in none."""
    cams = ring_cameras(3, 3.0, 1.5, (0, 0, 0.5), 64, 48)
    u, v = np.array([0, 63, 10]), np.array([0, 47, 30])
    o, d = cams.rays_at(1, u + 0.5, v + 0.5)
    right = cams.rays_at(1, np.array([64.5]), np.array([5.5]))
    side = cams.centres[1] + np.cross(cams.forward[1], [0.0, 0.0, 1.0])
    points = np.vstack([o + d, o[:1] - d[:1], right[0] + right[1], side])
    pu, pv, inside, z = cams.pixels(1, points)
    assert inside.tolist() == [True, True, True, False, False, False]
    assert pu[:3].tolist() == u.tolist() and pv[:3].tolist() == v.tolist()
    assert (pu[3:] == 0).all() and (pv[3:] == 0).all() and z[3] < 0


def test_pixel_grid_rays_use_pixel_centres():
    cams = ring_cameras(1, 3.0, 1.5, (0, 0, 0.5), 8, 6)
    o, d = cams.rays(0)
    assert d.shape == (48, 3)
    uv, _ = cams.project(0, o + d)  # a point one unit along each ray
    v, u = np.mgrid[0:6, 0:8]
    np.testing.assert_allclose(uv, np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1), atol=1e-9)


def test_downscale_scales_intrinsics_and_area_averages_masks():
    cap = small_capture(n_views=3, width=64, height=48)
    small = cap.downscaled(2)
    assert small.images.shape == (3, 24, 32, 3) and small.masks.shape == (3, 24, 32)
    point = np.array([[0.0, 0.0, 0.8]])
    uv_full, _ = cap.cameras.project(0, point)
    uv_small, _ = small.cameras.project(0, point)
    np.testing.assert_allclose(uv_small, uv_full / 2, atol=1e-9)
    # area rule: each small mask pixel is the mean of its 2x2 footprint
    np.testing.assert_allclose(small.masks[0], cap.masks[0].reshape(24, 2, 32, 2).mean((1, 3)), atol=1e-6)
    np.testing.assert_allclose(small.images[1], cap.images[1].reshape(24, 2, 32, 2, 3).mean((1, 3)), atol=1e-6)


def test_select_views_modes():
    assert select_views(10, "all").tolist() == list(range(10))
    assert select_views(10, "first", n=3).tolist() == [0, 1, 2]
    assert select_views(10, "every", every=4).tolist() == [0, 4, 8]
    a = select_views(10, "random", n=4, seed=1)
    assert len(set(a.tolist())) == 4 and a.tolist() == sorted(a.tolist())
    assert a.tolist() == select_views(10, "random", n=4, seed=1).tolist()
    with pytest.raises(ConfigError, match="views.n"):
        select_views(10, "first")
    with pytest.raises(ValueError):
        select_views(10, "sometimes", n=2)


def test_subset_keeps_views_aligned():
    cap = small_capture(n_views=6)
    sub = cap.subset([4, 1])
    assert sub.names == [cap.names[4], cap.names[1]]
    np.testing.assert_array_equal(sub.images[0], cap.images[4])
    np.testing.assert_array_equal(sub.masks[1], cap.masks[1])
    np.testing.assert_array_equal(sub.cameras.c2w[0], cap.cameras.c2w[4])


def test_similarity_round_trip_and_to_input():
    rot = look_at_c2w(np.array([1.0, 2.0, 3.0]), np.zeros(3))[:3, :3]
    sim = Similarity(0.25, rot, np.array([1.0, -2.0, 0.5]))
    pts = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(sim.inverse().apply_points(sim.apply_points(pts)), pts, atol=1e-12)
    cap = small_capture(n_views=3)
    moved = cap.transformed(sim)
    assert moved.fruit.radius == pytest.approx(cap.fruit.radius * 0.25)
    back = moved.transformed(moved.to_input)
    np.testing.assert_allclose(back.cameras.c2w, cap.cameras.c2w, atol=1e-12)
    assert back.to_input.is_identity(1e-12)
    # moved cameras still project a moved point to the same pixel
    p = np.array([[0.1, 0.2, 0.6]])
    np.testing.assert_allclose(moved.cameras.project(0, sim.apply_points(p))[0], cap.cameras.project(0, p)[0], atol=1e-9)


def test_check_rigid_rejects_singular_and_sheared():
    good = look_at_c2w(np.array([3.0, 0, 1]), np.zeros(3))
    np.testing.assert_allclose(check_rigid(good + 1e-5, "m")[:3, :3] @ check_rigid(good + 1e-5, "m")[:3, :3].T,
                               np.eye(3), atol=1e-12)
    singular = good.copy()
    singular[:3, 0] = 0
    with pytest.raises(ValueError, match="not invertible"):
        check_rigid(singular, "frame 3")
    sheared = good.copy()
    sheared[:3, 0] *= 2
    with pytest.raises(ValueError, match="not a rotation"):
        check_rigid(sheared, "frame 3")


def test_roi_estimate_from_cameras_contains_target():
    cams = ring_cameras(12, 3.0, 1.5, (0.3, -0.2, 0.5), 64, 48)
    np.testing.assert_allclose(nearest_point_to_axes(cams), [0.3, -0.2, 0.5], atol=1e-9)
    roi = estimate_roi(cams)
    assert roi.contains(np.array([[0.3, -0.2, 0.5]]))[0]
    assert not roi.contains(cams.centres).any()


def test_roi_validation():
    with pytest.raises(ValueError, match="lo < hi"):
        ROI((0, 0, 0), (1, -1, 1))
    with pytest.raises(ValueError, match="6 numbers"):
        ROI.from_list([0, 1])


def test_cameras_broadcast_one_intrinsic_to_every_view_and_refuse_a_wrong_count():
    cams = Cameras(np.eye(4)[None].repeat(2, 0), 50.0, [50.0, 51.0], 32.0, 24.0, 64, 48)
    assert cams.fx.shape == (2,) and cams.fy.tolist() == [50.0, 51.0]
    with pytest.raises(ValueError):
        Cameras(np.eye(4)[None].repeat(2, 0), [50.0, 50.0, 50.0], 50.0, 32.0, 24.0, 64, 48)
    with pytest.raises(ValueError):
        Cameras(np.zeros((2, 3, 3)), 50.0, 50.0, 32.0, 24.0, 64, 48)  # 9 numbers are no 4x4 matrix


def test_area_resized_masks_stay_fractions():
    """cv2's INTER_AREA sums a 2048x1536 mask of ones to 1.0000001 at 373x280; BCE refuses a target past 1."""
    from fruitsplat.capture import resize_area

    ones = np.ones((1536, 2048), np.float32)
    small = resize_area(ones, (373, 280))
    assert small.shape == (280, 373) and small.max() <= 1.0 and small.min() == pytest.approx(1.0)
    rgb = np.full((1536, 2048, 3), 200, np.uint8)
    assert resize_area(rgb, (373, 280)).dtype == np.uint8
