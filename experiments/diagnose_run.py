"""A finished run folder -> its count re-made from its model.pt with today's export, counter and diagnosis.

    python experiments/diagnose_run.py RUN_DIR [overrides ...]

Reads RUN_DIR/.hydra/overrides.yaml (overrides apply on top, e.g. export.fruit_threshold=0.5), loads the
fitted model, and prints the summary with a cause for every miss and false positive; writes nothing.
Use it to see why an older run missed fruit without fitting again.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from fruitsplat.backends import make_backend
from fruitsplat.config import compose
from fruitsplat.pipeline import (RunResult, StageRecord, diagnose_stage, evaluate_stage, export_and_count, load_stage,
                                 segment_stage, size_stage)
from saved_run import run_overrides  # this folder, first on the path of a script


def rediagnose(run: Path, overrides: list[str]) -> RunResult:
    saved = run_overrides(run)
    conf = compose("config", [*saved, *overrides])
    capture = segment_stage(load_stage(conf), conf, progress=False)
    backend = make_backend(conf.backend, conf.device).load(run / "model.pt")
    stages = {}
    t0 = time.perf_counter()
    size = size_stage(backend, capture, conf)
    capture, cloud, stats, count = export_and_count(backend, capture, conf, size)
    stages["export+count"] = StageRecord(time.perf_counter() - t0, 0.0)
    metrics = evaluate_stage(count, capture, conf)
    diagnosis = diagnose_stage(count, cloud, capture, backend, conf, size, metrics)
    return RunResult(capture, backend, cloud, stats, count, metrics, stages, size=size, diagnosis=diagnosis)


if __name__ == "__main__":
    from fruitsplat.pipeline import summary

    print(summary(rediagnose(Path(sys.argv[1]), sys.argv[2:])))
