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
    out = run_app(f"data.path={dataset}", "data.views.mode=every", "data.views.every=2", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "views        3 at 64x48 px" in out.stdout
    assert "fruit pixels" in out.stdout and "roi" in out.stdout


def test_app_rejects_unknown_key_and_wrong_type(dataset, tmp_path):
    out = run_app(f"data.path={dataset}", "data.colour=red", cwd=tmp_path)
    assert out.returncode != 0 and "Key 'colour' not in 'DataConfig'" in out.stderr
    out = run_app(f"data.path={dataset}", "data.downscale=half", cwd=tmp_path)
    assert out.returncode != 0 and "data.downscale" in out.stderr
    out = run_app("data=colmap", f"data.path={dataset}", "data.sfm.matcher=spatial", cwd=tmp_path)
    assert out.returncode != 0 and "expected one of [exhaustive, sequential]" in out.stderr


def test_app_missing_path_and_bad_dataset_give_one_line_errors(tmp_path):
    out = run_app(cwd=tmp_path)
    assert out.returncode == 2 and "config key 'data.path' is required" in out.stderr
    assert "Traceback" not in out.stderr
    (tmp_path / "empty").mkdir()
    out = run_app(f"data.path={tmp_path / 'empty'}", cwd=tmp_path)
    assert out.returncode == 2 and "transforms.json: file not found" in out.stderr
    assert "Traceback" not in out.stderr
