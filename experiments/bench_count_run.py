"""Seconds of the count stage on a finished run's exported cloud, with whichever fruitsplat is first on the path.

    python experiments/bench_count_run.py RUN_DIR [overrides ...]

Reads RUN_DIR/.hydra/overrides.yaml (overrides apply on top), loads the run's capture and its fruit_points.ply,
counts it with this code's counter and prints one JSON line: the code's location, count seconds, count and F1.
Run it through bench_ab.py to compare two checkouts on the same cloud.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import fruitsplat
from fruitsplat.config import compose
from fruitsplat.pipeline import count_stage, evaluate_stage, known_size, load_stage
from saved_run import run_overrides, saved_cloud  # this folder, first on the path of a script


def main() -> None:
    run = Path(sys.argv[1])
    saved = run_overrides(run)
    conf = compose("config", [*saved, *sys.argv[2:]])
    capture = load_stage(conf)
    size = known_size(conf, capture)
    cloud = saved_cloud(run, capture)
    start = time.perf_counter()
    result = count_stage(cloud, capture, conf, size)
    seconds = time.perf_counter() - start
    f1 = (evaluate_stage(result, capture, conf) or {}).get("hungarian", {}).get("f1")
    print(json.dumps({"code": fruitsplat.__file__, "count_s": seconds, "count": result.count, "f1": f1}))


if __name__ == "__main__":
    main()
