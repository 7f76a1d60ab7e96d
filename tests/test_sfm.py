import cv2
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
    sfm._match_pairs(database, [(a, b) for i, a in enumerate(names) for b in names[i + 1:]])
    with pycolmap.Database.open(database) as db:
        assert db.num_cameras() == 1 and db.num_images() == len(names)
        assert db.num_matched_image_pairs() == len(names) * (len(names) - 1) // 2
    assert not (tmp_path / "pairs.txt").exists()


SFM_KILL_AT = {  # where `kill -9` strikes in run_sfm: in extraction, in matching, in mapping, while writing
    "extraction": ("import pycolmap\nreal = pycolmap.extract_features\n"
                   "def extract_and_die(*a, **k):\n    real(*a, **k)\n    os.kill(os.getpid(), signal.SIGKILL)\n"
                   "pycolmap.extract_features = extract_and_die\n"),
    "matching": ("import fruitsplat.io.sfm as s\n"
                 "s._match_pairs = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"),
    "mapping": ("import pycolmap\n"
                "pycolmap.incremental_mapping = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"),
    "writing": ("import fruitsplat.io.sfm as s\n"  # the new model written to its staging folder, nothing moved yet
                "s.keep_earlier_outputs = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"),
}


def test_sfm_keeps_an_earlier_model_and_recovers_from_a_kill_at_each_of_its_steps(unposed, tmp_path):
    """A folder with a model SfM did not write in this run (a user's, an earlier run's): SfM is killed in
    extraction, matching, mapping and writing in turn, and then runs through. The earlier model, cloud and
    transforms.json are never lost (kept whole in sfm_previous/), and no kill leaves anything that stops the next
    run (a stale staging folder made every rerun fail with 'File exists')."""
    import json
    import shutil
    import subprocess
    import sys

    root, _ = unposed
    copy = tmp_path / "kept"
    shutil.copytree(root / "images", copy / "images")
    earlier = {"sparse/0/cameras.txt": b"# the user's cameras\n", "sparse/0/images.txt": b"# the user's images\n",
               "sparse_pc.ply": b"ply the user's cloud", "transforms.json": b'{"frames": []}'}
    for rel, data in earlier.items():
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        (copy / rel).write_bytes(data)

    def earlier_files_whole():
        for rel, data in earlier.items():
            where = [p for p in [copy / rel, *(copy / "sfm_previous").glob(f"*/{rel}")] if p.is_file()]
            assert [p.read_bytes() for p in where] == [data], (rel, where)

    options = "SfMOptions(matcher='exhaustive', max_num_features=4000)"
    for step, patch in SFM_KILL_AT.items():
        code = ("import numpy, os, signal, sys\n" + patch + "from fruitsplat.io import SfMOptions, run_sfm\n"
                f"run_sfm(sys.argv[1], {options})\n")
        killed = subprocess.run([sys.executable, "-c", code, str(copy)], capture_output=True, text=True, timeout=300)
        assert killed.returncode == -9, (step, killed.stderr[-2000:])
        earlier_files_whole()
    with pytest.warns(UserWarning, match="SfM: kept the earlier sparse/0, sparse_pc.ply, transforms.json in"):
        report = run_sfm(copy, SfMOptions(matcher="exhaustive", max_num_features=4000))
    assert report.n_registered >= 0.9 * report.n_images
    for rel, data in earlier.items():
        assert (copy / "sfm_previous" / "1" / rel).read_bytes() == data, rel
    assert len(json.loads((copy / "transforms.json").read_text())["frames"]) == report.n_registered
    assert not (copy / ".sfm_work").exists()


def test_changed_photos_or_sfm_settings_run_sfm_again_instead_of_reading_the_old_model(unposed, tmp_path):
    """transforms.json hid changed photos and data.sfm settings behind an INFO line; it records what it was made
    from, and a photo edited since (or other settings) makes the next load run SfM again."""
    import shutil

    from fruitsplat.config import compose
    from fruitsplat.pipeline import load_stage

    root, _ = unposed
    copy = tmp_path / "changed"
    shutil.copytree(root / "images", copy / "images")
    args = ["data=colmap", f"data.path={copy}", "data.sfm.max_num_features=4000", "data.sfm.matcher=exhaustive"]
    first = load_stage(compose("config", args))
    again = load_stage(compose("config", args))  # nothing changed: the model is read, not made again
    assert not (copy / "sfm_previous").exists() and len(first) == len(again)
    photo = sorted((copy / "images").iterdir())[0]
    write_image(photo, cv2.flip(cv2.imread(str(photo))[:, :, ::-1], 1) / 255.0)
    with pytest.warns(UserWarning, match="SfM made it from other photos or data.sfm settings"):
        load_stage(compose("config", args))
    assert (copy / "sfm_previous" / "1" / "transforms.json").is_file()


def test_the_spatial_matcher_pairs_each_photo_with_its_nearest_by_gps_and_names_a_photo_without_one():
    from fruitsplat.io import sfm
    from fruitsplat.io.images import METRES_PER_DEGREE

    # a walk of 12 photos a metre apart, fixes near Zurich
    lat0, lon0 = 47.3769, 8.5417
    names = [f"p{i:02d}.jpg" for i in range(12)]
    gps = {n: np.array([lat0, lon0 + i / (METRES_PER_DEGREE * np.cos(np.radians(lat0))), 400.0])
           for i, n in enumerate(names)}
    pairs = sfm.spatial_pairs(names, gps, neighbours=2)
    assert ("p00.jpg", "p01.jpg") in pairs and ("p00.jpg", "p02.jpg") in pairs
    assert ("p00.jpg", "p03.jpg") not in pairs  # three metres off: not among the two nearest
    assert len(pairs) < 2 * len(names)  # linear in the photos, each pair once
    gps["p05.jpg"] = None
    with pytest.raises(SfMError, match="p05.jpg"):
        sfm.spatial_pairs(names, gps, neighbours=2)


def test_exif_gps_reads_the_fix_a_photo_was_written_with(tmp_path):
    from fruitsplat.io import sfm
    from fruitsplat.synth.photo import GPS_ORIGIN, gps_tags, photo_jpeg

    path = tmp_path / "p.jpg"
    path.write_bytes(photo_jpeg(np.zeros((8, 8, 3), np.uint8), 1, 24.0, 26.0, 90, gps_tags(np.array([30.0, -40.0, 2.0]))))
    fix = sfm.exif_gps(path)
    metres = sfm.local_metres(np.stack([fix, np.array(GPS_ORIGIN)]))
    assert np.allclose(metres[0] - metres[1], [30.0, -40.0, 2.0], atol=0.05)
    assert sfm.exif_gps(tmp_path / "missing.jpg") is None
