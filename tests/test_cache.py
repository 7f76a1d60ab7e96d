"""Caches keyed by content: an edited dataset is refitted, an unchanged one reused from anywhere, and two jobs
that meet one key at once compute it once."""

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import cv2
import pytest

from fruitsplat.config import compose
from fruitsplat.io import write_nerfstudio
from fruitsplat.pipeline import fit_key, fit_stage, load_stage
from scenes import small_capture

FIT = ["backend=splat_tiny", "backend.steps=3", "backend.checkpoint_every=0", "holdout_every=0", "record=false"]


@pytest.fixture()
def dataset(tmp_path):
    root = tmp_path / "ds"
    write_nerfstudio(small_capture(n_views=6), root)
    return root


def conf_for(path, *extra):
    return compose("config", ["data=folder", f"data.path={path}", *FIT, *extra])


def key_of(path, *extra):
    conf = conf_for(path, *extra)
    return fit_key(conf, load_stage(conf))


def flip_first_image(root: Path) -> None:
    image = sorted((root / "images").iterdir())[0]
    cv2.imwrite(str(image), cv2.imread(str(image))[:, ::-1])


def test_fit_key_follows_the_content_not_the_path(dataset, tmp_path, monkeypatch):
    key = key_of(dataset)
    monkeypatch.chdir(dataset.parent)
    assert key_of("ds") == key  # a relative path to the same data
    other = tmp_path / "elsewhere"
    other.mkdir()
    write_nerfstudio(small_capture(n_views=6, seed=1), other / "ds")
    monkeypatch.chdir(other)
    assert key_of("ds") != key  # the same relative path from another directory is another dataset
    assert key_of(dataset, "backend.steps=4") != key and key_of(dataset, "seed=1") != key
    flip_first_image(dataset)  # a flip keeps every image's mean colour, the old key's fingerprint
    assert key_of(dataset) != key


def test_fit_key_changes_with_the_cameras_in_transforms_json(dataset):
    key = key_of(dataset)
    meta = json.loads((dataset / "transforms.json").read_text())
    meta["frames"][2]["transform_matrix"][0][3] += 0.01
    (dataset / "transforms.json").write_text(json.dumps(meta))
    assert key_of(dataset) != key


def test_fit_key_changes_with_the_code(dataset, monkeypatch):
    import fruitsplat.cache

    key = key_of(dataset)
    monkeypatch.setattr(fruitsplat.cache, "code_version", lambda package="fruitsplat": "another version")
    assert key_of(dataset) != key


def test_a_fit_neutral_setting_reuses_the_fit_and_takes_effect(dataset, tmp_path):
    """backend.kernel decides how this process runs the model (the fit and the exporter's query), not what model a
    fit makes: changing it must not refit, and the reused fit must run with the new value, not the cached one."""
    cache = tmp_path / "fits"
    first = conf_for(dataset, "backend.kernel=torch", "backend.eval_every=0")
    assert fit_stage(load_stage(first), first, cache, progress=False)[2] is False
    again = conf_for(dataset, "backend.kernel=auto", "backend.eval_every=5")
    backend, _, reused = fit_stage(load_stage(again), again, cache, progress=False)
    assert reused and (backend.cfg.kernel.value, backend.cfg.eval_every) == ("auto", 5)
    assert key_of(dataset, "backend.steps=4") != key_of(dataset)  # a fit setting still makes another key


def test_dataset_edited_in_place_is_refitted_and_an_unchanged_one_reused(dataset, tmp_path):
    conf = conf_for(dataset)
    cache = tmp_path / "fits"
    assert fit_stage(load_stage(conf), conf, cache, progress=False)[2] is False
    assert fit_stage(load_stage(conf), conf, cache, progress=False)[2] is True
    flip_first_image(dataset)
    assert fit_stage(load_stage(conf), conf, cache, progress=False)[2] is False
    assert len(list(cache.glob("*/model.pt"))) == 2


def test_synthetic_dataset_key_changes_with_the_generator_code(monkeypatch):
    import fruitsplat.cache
    from fruitsplat.synth.dataset import cache_key

    conf = compose("config")
    key = cache_key(conf.scene, conf.cameras, conf.render)
    assert cache_key(replace(conf.scene, seed=1), conf.cameras, conf.render) != key
    monkeypatch.setattr(fruitsplat.cache, "code_version", lambda package="fruitsplat": "another generator")
    assert cache_key(conf.scene, conf.cameras, conf.render) != key


JOB = textwrap.dedent("""
    import json, sys
    from fruitsplat.config import compose
    from fruitsplat.pipeline import fit_stage, load_stage
    conf = compose("config", sys.argv[3:])
    _, _, reused = fit_stage(load_stage(conf), conf, __import__("pathlib").Path(sys.argv[1]), progress=False)
    open(sys.argv[2], "w").write(json.dumps(reused))
""")


def test_two_concurrent_jobs_with_the_same_key_fit_once_and_both_finish(dataset, tmp_path):
    """Both start before either has a model; one fits while the other waits on the entry's lock, then reuses it."""
    cache = tmp_path / "fits"
    args = ["data=folder", f"data.path={dataset}", "backend=splat_tiny", "backend.steps=60",
            "backend.checkpoint_every=20", "holdout_every=0", "threads=1"]
    logs = [(tmp_path / f"job{i}.out").open("w+") for i in range(2)]  # files: a full pipe would block a job
    jobs = [subprocess.Popen([sys.executable, "-c", JOB, str(cache), str(tmp_path / f"job{i}.json"), *args],
                             stdout=log, stderr=subprocess.STDOUT, text=True) for i, log in enumerate(logs)]
    for job in jobs:
        job.wait(timeout=300)
    outs = [log.seek(0) or log.read() for log in logs]
    assert all(job.returncode == 0 for job in jobs), [o[-2000:] for o in outs]
    reused = sorted(json.loads((tmp_path / f"job{i}.json").read_text()) for i in range(2))
    assert reused == [False, True]
    assert any("waiting for another job on the same fit" in o for o in outs)
    assert len(list(cache.glob("*/model.pt"))) == 1 and not list(cache.rglob("*.partial.pt"))
    assert not [p for p in cache.rglob("*") if p.name.endswith(".tmp")]


def test_entry_lock_is_released_when_its_holder_is_killed(tmp_path):
    from fruitsplat.cache import entry_lock

    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from fruitsplat.cache import entry_lock
        with entry_lock({str(tmp_path / 'entry')!r}):
            print('held', flush=True)
            time.sleep(600)
    """)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    os.kill(holder.pid, 9)
    holder.wait(timeout=30)
    with entry_lock(tmp_path / "entry"):  # would block forever if the lock outlived its holder
        pass


def test_an_edited_kernel_source_changes_the_code_version(tmp_path, monkeypatch):
    """The fits run compiled kernels (fruitsplat/backends/kernels/*.c): a cached fit must not outlive an edit to one."""
    import shutil

    import fruitsplat.cache
    from fruitsplat.cache import code_version

    package = tmp_path / "pkg"
    shutil.copytree(Path(fruitsplat.cache.__file__).parent / "backends" / "kernels", package)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = code_version("pkg")
    (package / "grid.c").write_text((package / "grid.c").read_text() + "\n/* edited */\n")
    code_version.cache_clear()  # one digest per process, since the code cannot change under a running job
    assert code_version("pkg") != before
