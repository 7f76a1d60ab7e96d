import hashlib

import cv2
import numpy as np
import pytest
from fruitsplat.config import compose
from fruitsplat.errors import DatasetError
from fruitsplat.io import LoadOptions, SfMOptions, read_nerfstudio, run_sfm
from fruitsplat.io.images import write_image
from fruitsplat.synth.dataset import cached, generate
from fruitsplat.synth.scene import MAIN_TREE, build_scene, _point_segment_distance

PAPER_COUNTS = {"apple": 283, "pear": 250, "plum": 781, "lemon": 326, "peach": 152, "mango": 1150}
SMALL = ["scene.fruit.count=40", "scene.leaves.count=2500", "scene.tree.crown_radii=[0.8,0.8,0.6]",
         "scene.tree.crown_centre_height=1.4", "scene.tree.trunk_height=0.7",
         "cameras.n_views=12", "cameras.resolution=96"]


def configs(*overrides: str, preset: str = "apple"):
    conf = compose("synth", [f"scene={preset}", "out=unused", *overrides])
    return conf.scene, conf.cameras, conf.render


def digest(root) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "apple"
    scene_p, cam_p, render_p = configs(*SMALL)
    report = generate(scene_p, cam_p, render_p, root, progress=False)
    return root, report, (scene_p, cam_p, render_p)


def test_same_seed_same_bytes_other_seed_other_scene(small, tmp_path):
    root, _, (scene_p, cam_p, render_p) = small
    generate(scene_p, cam_p, render_p, tmp_path / "again", progress=False)
    assert digest(root) == digest(tmp_path / "again")
    scene_p.seed = 1
    generate(scene_p, cam_p, render_p, tmp_path / "other", progress=False)
    other = digest(tmp_path / "other")
    assert other["fruits.json"] != digest(root)["fruits.json"]
    assert other["images/view_0000.png"] != digest(root)["images/view_0000.png"]


def test_dataset_loads_with_all_views_masks_and_truth(small):
    root, report, (_, cam_p, _) = small
    cap = read_nerfstudio(root)
    assert len(cap) == cam_p.n_views and cap.masks is not None and cap.masks.max() == 1.0
    assert cap.images.shape[1:] == (96, 96, 3)
    assert cap.truth is not None and int((cap.truth.on_tree & cap.truth.in_roi).sum()) == 40 == report.n_fruit_truth
    assert cap.fruit.name == "apple" and cap.fruit.radius == pytest.approx(0.04)
    assert cap.source.roi == "scene.json"
    assert (root / "contact_sheet.png").is_file()
    assert not list(root.parent.glob(".apple.tmp-*"))


def test_masks_agree_with_instances_and_centres_project_into_masks(small):
    import cv2

    root, _, _ = small
    cap = read_nerfstudio(root)
    inst = np.stack([cv2.imread(str(root / "instances" / n), cv2.IMREAD_UNCHANGED).astype(np.int64) - 1
                     for n in cap.names])
    # the masks are area fractions over the supersampled rays; the centre ray's instance is the hard mask
    hard = inst >= 0
    assert ((cap.masks > 0) & (cap.masks < 1)).any(), "supersampled masks must be soft at fruit edges"
    assert (cap.masks[hard] > 0).mean() > 0.99 and hard[cap.masks == 1].mean() > 0.99
    agree = ((cap.masks >= 0.5) & hard).sum() / ((cap.masks >= 0.5) | hard).sum()
    assert agree > 0.8, agree
    t = cap.truth
    for k in np.flatnonzero(t.on_tree & (t.n_views > 0)):
        hit = False
        for i in range(len(cap)):
            if not (inst[i] == t.ids[k]).any():
                continue
            (u, v), = cap.cameras.project(i, t.centres[k][None])[0]
            r0, c0 = int(v), int(u)
            window = inst[i, max(r0 - 1, 0): r0 + 2, max(c0 - 1, 0): c0 + 2]
            hit |= bool((window == t.ids[k]).any() and cap.masks[i, min(max(r0, 0), 95), min(max(c0, 0), 95)] >= 0)
        assert hit, f"fruit {k} is marked visible but its centre projects onto none of its pixels"


def test_no_fruit_overlaps_another_or_the_wood():
    scene_p, _, _ = configs(*SMALL)
    scene = build_scene(scene_p)
    fr = scene.fruit
    bound = fr.radii.max(1)
    d = np.linalg.norm(fr.centres[:, None] - fr.centres[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= bound[:, None] + bound[None] - 1e-6)
    main = (fr.tree == MAIN_TREE) & fr.on_tree
    dist = _point_segment_distance(fr.centres[main], scene.wood_segments)
    assert np.all(dist >= bound[main, None] + scene.wood_radii[None] - 1e-6)
    touching = (d <= bound[:, None] + bound[None] + 1e-6).any(1)
    assert touching.sum() >= 4, "clusters of touching fruit should exist"


def test_distractors_lie_outside_the_roi():
    scene_p, _, _ = configs(*SMALL)
    scene = build_scene(scene_p)
    fr = scene.fruit
    inside = scene.roi.contains(fr.centres)
    main_on_tree = (fr.tree == MAIN_TREE) & fr.on_tree
    assert inside[main_on_tree].all()
    assert (~fr.on_tree).sum() >= 1 and (fr.tree != MAIN_TREE).sum() >= 1
    assert not inside[~main_on_tree].any()


@pytest.mark.parametrize("preset", list(PAPER_COUNTS))
def test_presets_compose_and_build_with_paper_counts(preset):
    scene_p, _, _ = configs(preset=preset)
    assert scene_p.fruit.name == preset and scene_p.fruit.count == PAPER_COUNTS[preset]
    scene = build_scene(scene_p)
    truth = scene.fruit.on_tree & (scene.fruit.tree == MAIN_TREE)
    assert truth.sum() == PAPER_COUNTS[preset]


def test_leaf_count_dials_occlusion(tmp_path):
    light = generate(*configs(*SMALL, "scene.leaves.count=500"), tmp_path / "light", progress=False)
    heavy = generate(*configs(*SMALL, "scene.leaves.count=8000"), tmp_path / "heavy", progress=False)
    assert heavy.mean_fruit_px < 0.8 * light.mean_fruit_px


def test_synthetic_cache_is_reused(tmp_path):
    args = configs(*SMALL, "cameras.n_views=3")
    first = cached(*args, tmp_path, progress=False)
    stamp = (first / "transforms.json").stat().st_mtime_ns
    second = cached(*args, tmp_path, progress=False)
    assert second == first and (second / "transforms.json").stat().st_mtime_ns == stamp
    other = cached(*configs(*SMALL, "cameras.n_views=3", "scene.seed=5"), tmp_path, progress=False)
    assert other != first


def test_sfm_registers_views_of_a_small_preset(tmp_path):
    # one ring, 12 degrees between neighbours: how a person walks around a tree
    scene_p, cam_p, render_p = configs(*SMALL, "cameras.n_views=30", "cameras.resolution=400",
                                       "cameras.placement=rings", "cameras.rings=1", "cameras.min_elevation_deg=20")
    ds = generate(scene_p, cam_p, render_p, tmp_path / "ds", progress=False).path
    cap = read_nerfstudio(ds, LoadOptions(masks=False))
    unposed = tmp_path / "unposed"
    for name, im in zip(cap.names, cap.images):
        write_image(unposed / "images" / name, im)
    report = run_sfm(unposed, SfMOptions(max_num_features=4000))
    assert report.n_registered >= 0.9 * 30


def test_exif_orientation_turns_stored_pixels_upright(tmp_path):
    from fruitsplat.io.images import read_image
    from fruitsplat.synth.photo import photo_jpeg

    upright = np.zeros((30, 40, 3), np.uint8)
    upright[:10, :20] = (250, 20, 20)  # a red block top left: any wrong turn moves it
    for orientation in (1, 3, 6, 8):
        path = tmp_path / f"o{orientation}.jpg"
        path.write_bytes(photo_jpeg(upright, orientation, 35.0, 35.0, 95))
        back = read_image(path)
        assert back.shape == (30, 40, 3), orientation
        assert back[:10, :20, 0].mean() > 0.8 and back[20:, 20:, 0].mean() < 0.2, orientation


def test_sfm_copies_are_upright_like_the_loaders_images(tmp_path):
    """cv2's IMREAD_COLOR applies EXIF orientation by itself: the copies SfM matches on must be turned once, the
    way the loader turns the photos, or rotated shots get a wrong-way-up camera of their own."""
    from fruitsplat.io.sfm import prepare_images
    from fruitsplat.synth.photo import photo_jpeg

    upright = np.zeros((30, 40, 3), np.uint8)
    upright[:10, :20] = (250, 20, 20)
    names = []
    for orientation in (1, 3, 6, 8):
        names.append(f"o{orientation}.jpg")
        (tmp_path / names[-1]).write_bytes(photo_jpeg(upright, orientation, 35.0, 35.0, 95))
    copies = prepare_images(tmp_path, names, tmp_path / "copies", max_size=40)
    assert set(copies.full_sizes.values()) == {(40, 30)}
    for name in names:
        copy = cv2.imread(str(copies.folder / name), cv2.IMREAD_UNCHANGED)  # BGR, no EXIF in the copy
        assert copy.shape == (30, 40, 3), name
        assert copy[:10, :20, 2].mean() > 200 and copy[20:, 20:, 2].mean() < 50, name


def test_photo_capture_holds_only_photos_and_masks_for_the_loader(tmp_path):
    """render=photo: upright-readable JPEGs with EXIF focal, masks aligned with them, no poses the loader
    could read; the truth (fruits.json, cameras_true.json, scene_true.json) beside them."""
    import json

    from PIL import Image

    from fruitsplat.io.images import read_image, read_mask

    scene_p, cam_p, render_p = configs(*SMALL, "render=photo", "render.photo.width=128", "render.photo.height=96",
                                       "render.photo.rotated_fraction=0.5", preset="lemon")
    generate(scene_p, cam_p, render_p, tmp_path / "photos", progress=False)
    root = tmp_path / "photos"
    names = sorted(p.name for p in (root / "images").iterdir())
    assert len(names) == 12 and all(n.endswith(".jpg") for n in names)
    assert not (root / "transforms.json").exists() and not (root / "scene.json").exists()
    truth = json.loads((root / "cameras_true.json").read_text())
    orientations = {f["exif_orientation"] for f in truth["frames"]}
    assert 1 in orientations and orientations & {6, 8}  # some shots are stored rotated
    with Image.open(root / "images" / names[0]) as im:
        assert im.getexif().get_ifd(0x8769)[0xA405] == round(cam_p.focal_mm)  # a full-frame sensor
    under, turned = [], []
    for n in names:
        image = read_image(root / "images" / n)
        mask = read_mask(root / "semantics" / n.replace(".jpg", ".png"))
        assert image.shape[:2] == mask.shape == (96, 128)
        yellow = image[..., :2].mean(-1) - image[..., 2]
        under.append(yellow[mask > 0.5].mean())
        turned.append(yellow[mask[::-1, ::-1] > 0.5].mean())
    # lemons are yellow: yellower under the masks where image and mask line up than under a turned mask
    assert np.mean(under) > 1.5 * np.mean(turned)
    assert truth["k1"] == render_p.photo.k1 and json.loads((root / "fruits.json").read_text())["fruits"]


def test_the_instance_maps_the_count_reads_are_the_written_ones_at_the_capture_size(small):
    from fruitsplat.io.nerfstudio import read_instance_maps

    root, _, _ = small
    cap = read_nerfstudio(root)
    written = np.stack([cv2.imread(str(root / "instances" / n), cv2.IMREAD_UNCHANGED) for n in cap.names])
    np.testing.assert_array_equal(read_instance_maps(cap), written)
    half = cap.downscaled(2)
    assert read_instance_maps(half).shape == (len(cap), cap.height // 2, cap.width // 2)
    (root / "instances" / cap.names[0]).write_bytes(b"")  # a broken map is one clear error, naming the file
    with pytest.raises(DatasetError, match=str(root / "instances" / cap.names[0])):
        read_instance_maps(cap)



def test_photos_carry_a_phones_noisy_gps_without_moving_any_other_draw():
    import io

    from PIL import Image

    from fruitsplat.capture import Cameras
    from fruitsplat.frames import look_at_c2w
    from fruitsplat.io.images import METRES_PER_DEGREE
    from fruitsplat.synth.photo import GPS_ORIGIN, Photographer, PhotoParams

    eyes = np.array([[10.0, -3.0, 1.6], [11.0, -3.0, 1.6]])
    cams = Cameras(np.stack([look_at_c2w(e, e + [0, 3, 0]) for e in eyes]), 40.0, 40.0, 32, 24, 64, 48)
    rgb, mask = np.full((48, 64, 3), 0.5, np.float32), np.zeros((48, 64), np.float32)

    def shots(noise):
        photographer = Photographer(PhotoParams(enabled=True, gps_noise_m=noise, rotated_fraction=0), cams, 24.0)
        return [photographer.shoot(i, rgb, mask)[0] for i in range(2)]

    with_gps, without = shots(3.0), shots(0.0)
    for data, plain, eye in zip(with_gps, without, eyes):
        pixels = [np.asarray(Image.open(io.BytesIO(b))) for b in (data, plain)]
        assert np.array_equal(*pixels)  # the same photo: GPS draws from its own stream
        gps = Image.open(io.BytesIO(data)).getexif().get_ifd(0x8825)
        assert not Image.open(io.BytesIO(plain)).getexif().get_ifd(0x8825)
        lat = sum(v / 60**k for k, v in enumerate(gps[2]))
        north = (lat - GPS_ORIGIN[0]) * METRES_PER_DEGREE
        assert gps[1] == "N" and abs(north - eye[1]) < 15  # metres off, as a phone's fix is
