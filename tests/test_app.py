import subprocess
import sys

import pytest

from fruitsplat.io import write_nerfstudio
from scenes import small_capture


def run_app(*args, cwd):
    return subprocess.run([sys.executable, "-m", "fruitsplat", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("app") / "ds"
    write_nerfstudio(small_capture(n_views=6), root)
    return root


def test_app_prints_dataset_summary(dataset, tmp_path):
    out = run_app("data=folder", f"data.path={dataset}", "data.views.mode=every", "data.views.every=2", "stop_after=data",
                  cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "views        3 at 64x48 px" in out.stdout
    assert "fruit pixels" in out.stdout and "roi" in out.stdout


def test_app_rejects_unknown_key_and_wrong_type(dataset, tmp_path):
    out = run_app("data=folder", f"data.path={dataset}", "data.colour=red", cwd=tmp_path)
    assert out.returncode != 0 and "Key 'colour' not in 'DataConfig'" in out.stderr
    out = run_app("data=folder", f"data.path={dataset}", "data.downscale=half", cwd=tmp_path)
    assert out.returncode != 0 and "data.downscale" in out.stderr
    out = run_app("data=colmap", f"data.path={dataset}", "data.sfm.matcher=vocabtree", cwd=tmp_path)
    assert out.returncode != 0 and "expected one of [exhaustive, sequential, spatial]" in out.stderr
    out = run_app("data=folder", f"data.path={dataset}", "backend=nerf", "backend.kernel=fast", cwd=tmp_path)
    assert out.returncode != 0 and "expected one of [auto, torch, c]" in out.stderr


def test_app_missing_path_and_bad_dataset_give_one_line_errors(tmp_path):
    out = run_app("data=folder", cwd=tmp_path)
    assert out.returncode == 2 and "config key 'data.path' is required" in out.stderr
    assert "Traceback" not in out.stderr
    (tmp_path / "empty").mkdir()
    out = run_app("data=folder", f"data.path={tmp_path / 'empty'}", cwd=tmp_path)
    assert out.returncode == 2 and "transforms.json: file not found" in out.stderr
    assert "Traceback" not in out.stderr


def test_default_synthetic_data_is_generated_then_reused(tmp_path):
    small = ["scene.fruit.count=20", "scene.leaves.count=1000", "cameras.n_views=4", "cameras.resolution=48",
             f"data.cache_dir={tmp_path / 'cache'}", "stop_after=data"]
    first = run_app(*small, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "views        4 at 48x48 px" in first.stdout and "truth        20 fruit on the tree in the ROI" in first.stdout
    assert "render apple" in first.stderr  # progress bar while generating
    second = run_app(*small, cwd=tmp_path)
    assert second.returncode == 0 and "render apple" not in second.stderr  # reused from the cache
    assert len([p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]) == 1  # .lock files aside


def test_synth_command_writes_dataset(tmp_path):
    out = subprocess.run([sys.executable, "-c", "from fruitsplat.app import synth_main; synth_main()",
                          "scene=lemon", "scene.seed=3", "scene.fruit.count=15", "scene.leaves.count=800",
                          "cameras.n_views=3", "cameras.resolution=40", f"out={tmp_path / 'lemon'}"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "15 fruit on the tree in the ROI" in out.stdout
    assert (tmp_path / "lemon" / "transforms.json").is_file() and (tmp_path / "lemon" / "contact_sheet.png").is_file()
    assert not (tmp_path / "outputs").exists()  # a generator leaves no Hydra run folder behind
    again = subprocess.run([sys.executable, "-c", "from fruitsplat.app import synth_main; synth_main()",
                            "scene=lemon", f"out={tmp_path / 'lemon'}"], capture_output=True, text=True,
                           cwd=tmp_path, timeout=300)
    assert again.returncode == 2 and "a dataset exists already" in again.stderr
