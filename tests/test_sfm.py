import numpy as np
import pytest

from fruitsplat.errors import SfMError
from fruitsplat.frames import Similarity
from fruitsplat.io import SfMOptions, read_nerfstudio, run_sfm
from fruitsplat.io.images import write_image
from scenes import render_scene, ring_cameras

# pycolmap SfM on rendered photos: over a minute on 2 cores (pytest -m 'not slow' skips them)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def unposed(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm")
    cams = ring_cameras(20, 3.2, 1.8, (0, 0, 0.4), 400, 300)
    images, _ = render_scene(cams, np.array([[0.0, 0.0, 0.8]]), 0.12)
    for i, im in enumerate(images):
        write_image(root / "images" / f"view_{i:03d}.png", im)
    return root, cams


def test_sfm_registers_views_and_recovers_centres(unposed):
    root, cams = unposed
    report = run_sfm(root, SfMOptions(matcher="exhaustive", max_num_features=4000))
    assert report.n_registered >= 0.9 * report.n_images
    assert (root / "transforms.json").is_file() and (root / "sparse" / "0").is_dir()
    cap = read_nerfstudio(root)  # the next run skips SfM: the layout is complete
    assert len(cap) == report.n_registered and cap.points is not None
    truth = np.stack([cams.centres[int(n[5:8])] for n in cap.names])
    sim = Similarity.fit(cap.cameras.centres, truth)
    aligned = sim.apply_points(cap.cameras.centres)
    rms = np.sqrt(((aligned - truth) ** 2).sum(1).mean())
    assert rms < 0.02 * 3.2, f"camera centres off by {rms:.3f} after similarity alignment"
    # the recovered orientations agree too: forward axes after rotation
    fwd = cap.cameras.forward @ sim.rotation.T
    truth_fwd = np.stack([cams.forward[int(n[5:8])] for n in cap.names])
    assert np.degrees(np.arccos(np.clip((fwd * truth_fwd).sum(1), -1, 1))).max() < 2.0


def test_sfm_with_known_intrinsics_keeps_them(unposed, tmp_path):
    import shutil

    root, cams = unposed
    copy = tmp_path / "known"
    shutil.copytree(root / "images", copy / "images")
    intr = [cams.fx[0], cams.fy[0], cams.cx[0], cams.cy[0]]
    report = run_sfm(copy, SfMOptions(max_num_features=4000, intrinsics=intr))
    assert report.n_registered >= 0.9 * report.n_images
    cap = read_nerfstudio(copy)
    np.testing.assert_allclose([cap.cameras.fx[0], cap.cameras.fy[0], cap.cameras.cx[0], cap.cameras.cy[0]], intr)


def test_sfm_fails_loudly_when_too_few_images_register(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(4):  # unrelated noise images share no geometry
        write_image(tmp_path / "images" / f"noise_{i}.png", rng.random((120, 160, 3)))
    with pytest.raises(SfMError, match=r"registered \d+ \(500 features\) of 4 images") as failed:
        run_sfm(tmp_path, SfMOptions(max_num_features=500, retry_max_num_features=None))
    assert not (tmp_path / "transforms.json").exists()
    # the advice names what was not tried: exhaustive matching was, more features were not
    assert "max_num_features=8192" in str(failed.value) and "matcher=exhaustive" not in str(failed.value)


def test_sfm_tries_again_with_more_features_and_records_both_tries(unposed, tmp_path):
    """32 SIFT features per image register none of these 20 views and 4,000 register them all (measured on this
    scene): the second try's model is written, with a warning and both tries in transforms.json."""
    import json
    import shutil

    root, _ = unposed
    copy = tmp_path / "retry"
    shutil.copytree(root / "images", copy / "images")
    with pytest.warns(UserWarning, match=r"registered \d+ of 20 images with data.sfm.max_num_features=32; "
                                         r"trying again with 4000"):
        report = run_sfm(copy, SfMOptions(max_num_features=32, retry_max_num_features=4000))
    assert report.n_registered >= 0.9 * report.n_images
    sfm = json.loads((copy / "transforms.json").read_text())["sfm"]
    assert sfm["max_num_features"] == 4000 and [t["max_num_features"] for t in sfm["tries"]] == [32, 4000]
    assert sfm["tries"][0]["n_registered"] < 0.8 * 20 <= sfm["tries"][1]["n_registered"]
    assert not (copy / ".sfm_work").exists()  # the tries' features go once SfM has succeeded


def test_the_registration_advice_names_only_settings_not_yet_tried():
    from fruitsplat.io.sfm import Matcher, registration_advice

    assert "matcher=exhaustive" in registration_advice(SfMOptions(matcher=Matcher.sequential))
    assert "max_num_features" not in registration_advice(SfMOptions(max_num_features=8192))
    assert registration_advice(SfMOptions(max_num_features=8192)) == "Try more overlap between photos."
    # the second try already used them
    assert "max_num_features" not in registration_advice(SfMOptions(max_num_features=4096))
    assert "max_num_features=8192" in registration_advice(SfMOptions(retry_max_num_features=None))


def test_a_failed_sfm_keeps_every_tries_matches_for_a_rerun_but_not_for_changed_photos(tmp_path, caplog):
    """Features and matches are the slow part (12 min for 100 photos of 2048 px): a rerun with other mapping
    settings starts at the mapper for the first try and the second, unless a photo changed."""
    import logging

    rng = np.random.default_rng(1)
    for i in range(4):
        write_image(tmp_path / "images" / f"noise_{i}.png", rng.random((120, 160, 3)))
    opts = SfMOptions(max_num_features=500, retry_max_num_features=1000)
    with pytest.warns(UserWarning, match="trying again with 1000"), pytest.raises(SfMError, match=r"\(1000 features\)"):
        run_sfm(tmp_path, opts)
    for features in (500, 1000):
        assert (tmp_path / ".sfm_work" / f"features_{features}" / "matched.json").is_file()
    caplog.clear()  # the first run's lines, where an earlier test left INFO on
    with (caplog.at_level(logging.INFO, logger="fruitsplat.io.sfm"), pytest.warns(UserWarning),
          pytest.raises(SfMError)):
        run_sfm(tmp_path, SfMOptions(max_num_features=500, retry_max_num_features=1000, min_registered_fraction=0.9))
    assert caplog.text.count("reused") == 2 and "extracting SIFT features" not in caplog.text
    caplog.clear()
    write_image(tmp_path / "images" / "noise_0.png", rng.random((120, 160, 3)))  # new content, new mtime
    with (caplog.at_level(logging.INFO, logger="fruitsplat.io.sfm"), pytest.warns(UserWarning),
          pytest.raises(SfMError)):
        run_sfm(tmp_path, opts)
    assert "reused" not in caplog.text and caplog.text.count("extracting SIFT features") == 2


def test_batched_extraction_and_matching_cover_every_image_and_pair_with_one_camera(unposed, tmp_path, monkeypatch):
    """Features and matches go to COLMAP a batch at a time (for progress and Ctrl-C): the later batches must
    join the first batch's camera, and together the batches must match every pair once."""
    import pycolmap

    from fruitsplat.io import sfm

    root, _ = unposed
    names = sfm.list_images(root / "images")[:7]
    monkeypatch.setattr(sfm, "EXTRACT_BATCH", 3)
    monkeypatch.setattr(sfm, "MATCH_BATCH", 4)
    database = tmp_path / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 500
    sfm._extract(database, root / "images", names, pycolmap.CameraMode.SINGLE, pycolmap.ImageReaderOptions(),
                 extraction)
    sfm._match_all_pairs(database, names)
    with pycolmap.Database.open(database) as db:
        assert db.num_cameras() == 1 and db.num_images() == len(names)
        assert db.num_matched_image_pairs() == len(names) * (len(names) - 1) // 2
    assert not (tmp_path / "pairs.txt").exists()
