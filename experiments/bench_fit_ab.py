"""Seconds per step of one short fit of the default apple scene, with whichever fruitsplat is first on the path:
run it alternately with PYTHONPATH pointing at two checkouts to compare them side by side.

    PYTHONPATH=CHECKOUT python experiments/bench_fit_ab.py splat|nerf STEPS

Prints one JSON line (the code's location, backend, steps, seconds per step of the whole fit call).
"""

import dataclasses
import json
import sys
import time

import torch

import fruitsplat
from fruitsplat.backends import make_backend
from fruitsplat.config import compose
from fruitsplat.pipeline import load_stage, split_views


def main() -> None:
    backend_name, steps = sys.argv[1], int(sys.argv[2])
    conf = compose("config", [f"backend={backend_name}", "threads=2"])
    train, _ = split_views(load_stage(conf), conf.holdout_every)
    backend = make_backend(dataclasses.replace(conf.backend, steps=steps, eval_every=0, checkpoint_every=0), "cpu")
    torch.set_num_threads(2)
    start = time.perf_counter()
    try:  # the shared fit loop, or a checkout from before it, where each backend had its own
        from fruitsplat.backends import fit
    except ImportError:
        backend.fit(train, progress=False)
    else:
        fit(backend, train, progress=False)
    seconds = time.perf_counter() - start
    print(json.dumps({"code": fruitsplat.__file__, "backend": backend_name, "steps": steps,
                      "s_per_step": seconds / steps}))


if __name__ == "__main__":
    main()
