"""The canonical frame and the ROI found from cameras and sparse points alone, in any input frame."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fruitsplat.capture import ROI, Cameras
from fruitsplat.frames import Similarity, look_at_c2w
from fruitsplat.orient import (FrameOptions, crown_roi, grow_to_fruit, orient, place, pressed_faces, roi_cut_report,
                               visible_fraction)
from scenes import ring_cameras

TREE = np.array([0.0, 0.0, 1.0])  # crown centre, 1.2 m above the ground at z = 0


def random_similarity(rng, scale_range=(0.1, 10.0)) -> Similarity:
    scale = float(np.exp(rng.uniform(*np.log(scale_range))))
    return Similarity(scale, Rotation.random(random_state=rng).as_matrix(), rng.uniform(-50, 50, 3))


def ground_and_crown(rng, n_ground=1500, n_crown=300, neighbour=True) -> np.ndarray:
    """Sparse points of a flat ground, a crown of radius 0.6 around TREE and (optionally) a neighbour tree."""
    ground = np.c_[rng.uniform(-8, 8, (n_ground, 2)), rng.normal(0, 0.003, n_ground)]
    crown = TREE + rng.normal(size=(n_crown, 3)) * 0.3
    parts = [ground, crown]
    if neighbour:
        parts.append(np.array([4.0, 0.0, 1.0]) + rng.normal(size=(n_crown, 3)) * 0.3)
    return np.concatenate(parts)


def test_similarity_fit_recovers_a_random_similarity():
    rng = np.random.default_rng(1)
    sim = random_similarity(rng)
    src = rng.normal(size=(20, 3))
    fit = Similarity.fit(src, sim.apply_points(src))
    np.testing.assert_allclose(fit.matrix(), sim.matrix(), atol=1e-9 * max(1.0, sim.scale * 50))
    with pytest.raises(ValueError, match="collinear"):
        Similarity.fit(np.outer(np.arange(5.0), [1, 0, 0]), np.outer(np.arange(5.0), [0, 1, 0]))


def test_canonical_frame_is_the_same_for_every_similar_copy_of_a_capture():
    rng = np.random.default_rng(0)
    cams = ring_cameras(24, 3.5, 1.8, TREE, 96, 72)
    points = ground_and_crown(rng)
    base, base_roi = place(cams, points)
    ref = cams.transformed(base.to_canonical)
    np.testing.assert_allclose(np.median(np.linalg.norm(ref.centres, axis=1)), 1.0)
    assert base.up_from == "ground"
    for _ in range(4):
        sim = random_similarity(rng)
        moved, moved_roi = place(cams.transformed(sim), sim.apply_points(points))
        np.testing.assert_allclose(cams.transformed(sim).transformed(moved.to_canonical).c2w, ref.c2w, atol=1e-6)
        np.testing.assert_allclose(moved_roi.to_list(), base_roi.to_list(), atol=1e-6)
        # the canonical frame's z is the input's up, carried along by the similarity
        np.testing.assert_allclose(moved.up, sim.rotation @ np.array([0, 0, 1.0]), atol=1e-3)


def test_ground_plane_fixes_the_tilt_a_partial_ring_leaves_in_the_cameras_up():
    rng = np.random.default_rng(2)
    # a half ring seen from 40° above: every camera pitches down toward the tree, and on half a ring
    # the pitch does not cancel, so the mean camera up leans toward the tree
    angles = np.linspace(0, np.pi, 12)
    eyes = TREE + 3.5 * np.c_[np.cos(angles) * np.cos(0.7), np.sin(angles) * np.cos(0.7), np.full(12, np.sin(0.7))]
    cams = Cameras(np.stack([look_at_c2w(e, TREE) for e in eyes]), 80.0, 80.0, 48, 36, 96, 72)
    points = ground_and_crown(rng, neighbour=False)
    by_cameras = orient(cams, points, FrameOptions(up="cameras"))
    assert np.degrees(np.arccos(by_cameras.up[2])) > 10
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        found = orient(cams, points)
    assert found.up_from == "ground" and np.degrees(np.arccos(found.up[2])) < 0.5


def test_roi_holds_the_crown_but_not_the_ground_the_fallen_fruit_or_the_neighbour():
    rng = np.random.default_rng(3)
    cams = ring_cameras(30, 3.5, 1.8, TREE, 96, 72)
    o, roi = place(cams, ground_and_crown(rng))
    to_c = o.to_canonical
    crown = TREE + rng.normal(size=(500, 3)) * 0.2
    crown = crown[np.linalg.norm(crown - TREE, axis=1) < 0.55]
    assert roi.contains(to_c.apply_points(crown)).mean() == 1.0
    fallen = np.c_[rng.uniform(-0.6, 0.6, (50, 2)), np.full(50, 0.04)]
    assert not roi.contains(to_c.apply_points(fallen)).any()
    assert not roi.contains(to_c.apply_points(np.array([[4.0, 0.0, 1.0]]))).any()


def test_a_roi_cutting_dense_points_is_reported_with_numbers():
    rng = np.random.default_rng(4)
    cams = ring_cameras(30, 3.5, 1.8, TREE, 96, 72)
    o = orient(cams, ground_and_crown(rng))
    roi = crown_roi(cams.transformed(o.to_canonical), o.ground_height)
    inside = rng.uniform(roi.lo, roi.hi, (400, 3))
    assert roi_cut_report(roi, inside, o.ground_height) == []
    beyond = np.asarray(roi.hi) * [1.05, 0, 0] + rng.uniform([0, -0.1, -0.1], [0, 0.1, 0.1], (200, 3))
    lines = roi_cut_report(roi, np.concatenate([inside, beyond]), o.ground_height)
    assert len(lines) == 1 and "xmax" in lines[0] and "200 points" in lines[0]


def test_visible_fraction_counts_the_views_whose_image_holds_a_point():
    cams = ring_cameras(8, 3.5, 1.8, TREE, 96, 72)
    far_behind = -10 * cams.forward[0] + cams.centres[0]
    frac = visible_fraction(cams, np.stack([TREE, far_behind]))
    assert frac[0] == 1.0 and frac[1] < 1.0


def test_only_the_faces_fruit_press_against_move_out_and_only_as_far_as_the_modelled_box():
    roi, room = ROI((-1, -1, 0), (1, 1, 2)), ROI((-1.5, -1.5, -0.5), (1.5, 1.5, 2.5))
    r = 0.1
    centres = np.array([[0.0, 0.0, 1.95],  # crosses zmax
                        [0.0, 0.0, 2.05],  # its centre already past zmax (a sphere fit of a cut fruit)
                        [-0.95, 0.0, 1.0],  # crosses xmin
                        [0.0, 0.85, 1.0],  # 1.5 radii inside ymax: whole inside
                        [0.0, 0.0, 1.0]])
    assert pressed_faces(roi, centres, r) == {"zmax": 2, "xmin": 1}
    grown, moved = grow_to_fruit(roi, centres, r, room)
    assert moved == {"zmax": 2, "xmin": 1}
    assert grown.to_list() == [-1.5, -1, 0, 1, 1, 2.5]
    # a face the room does not reach past stays, and says so by not being listed
    same, moved = grow_to_fruit(roi, centres, r, ROI((-1, -1.5, -0.5), (1.5, 1.5, 2.0)))
    assert same == roi and moved == {}
