"""The whole `fruitsplat` command on small synthetic trees must count right, not just run: a regression in the
data, export, count or evaluation stage fails here in well under a minute.

The backend is the oracle (the true surfaces the training views see, fruitsplat/backends/oracle): on 2 CPU cores no
trained backend reaches a meaningful count in the time a default test run can give (test_splat.py and test_nerf.py
check that their fits learn). What the oracle's cloud gives the counter here is the ceiling any
backend is measured against, so F1 0.9 is a floor with room: these trees count F1 1.0 today.
"""

import json
import os
import subprocess
import sys

import pytest

SMALL_TREE = ["scene.fruit.count=20", "scene.leaves.count=1000", "cameras.n_views=20", "cameras.resolution=96",
              "render.sparse_points=2000", "backend=oracle", "holdout_every=0", "record=false", "export.progress=false"]


@pytest.mark.parametrize("preset", [["scene.seed=0"], ["scene=lemon", "fruit=lemon", "scene.seed=3"]],
                         ids=["apple seed 0", "lemon seed 3"])
def test_the_command_counts_a_small_tree_with_f1_at_least_0_9(preset, tmp_path):
    env = {**os.environ, "FRUITSPLAT_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-m", "fruitsplat", *SMALL_TREE, *preset, "hydra.run.dir=run"],
                         capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["truth"] == 20 and m["status"] == "complete"
    assert m["f1"] >= 0.9, (m["f1"], m["diagnosis"]["missed"], m["diagnosis"]["false"])
