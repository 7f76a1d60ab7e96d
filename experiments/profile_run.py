"""Where a run's time goes: a fitted run folder -> torch.profiler split of training steps, and cProfile of the
export and the count, per backend.

    python experiments/profile_run.py RUN_DIR [--steps 20] [--warmup 5] [--tag NAME] [overrides ...]

The steps are the fit's own `train_step` at its last schedule stage, on the run's fitted model (so the number
of Gaussians, the occupancy grid and the image sizes are those of a late step), with fresh optimizer state.
Time is split by the `fs/...` scopes the trainers and the rasterizer mark (`torch.profiler.record_function`),
and by the aten operators that take most of it. The export and the count run once each under cProfile.
Writes experiments/results/profile_<backend>[_NAME].md.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from datetime import date
from pathlib import Path

import torch
from omegaconf import OmegaConf

from fruitsplat.backends import make_backend
from fruitsplat.backends.base import stage_at
from fruitsplat.config import compose
from fruitsplat.pipeline import count_stage, export_stage, load_stage, segment_stage, size_stage

RESULTS = Path(__file__).parent / "results"


def trainable(run: Path, conf, capture):
    """The run's fitted model, prepared to train on `capture` with fresh optimizer (and densifier) state."""
    backend = make_backend(conf.backend, conf.device).load(run / "model.pt")
    if conf.backend.name == "splat":
        from fruitsplat.backends.splat.gaussians import Densifier

        backend.gaussians.make_optimizers(backend.cfg.lr, backend.scene_scale)
        backend.densifier = Densifier(backend.cfg.densify, backend.scene_scale, backend.cfg.steps)
    elif conf.backend.name == "nerf":
        backend.optimizer = backend._optimizer()
    else:
        raise SystemExit(f"profile_run: backend {conf.backend.name} does not train")
    backend.prepare(capture)
    return backend, torch.Generator().manual_seed(backend.cfg.seed)


def profile_steps(backend, generator, steps: int, warmup: int) -> tuple[str, float]:
    cfg = backend.cfg
    stage = stage_at(cfg.schedule, cfg.steps - 1, cfg.steps)
    first = max(0, int(0.6 * cfg.steps))  # inside the densification window, so its cost is seen
    for step in range(first, first + warmup):
        backend.train_step(step, stage, generator)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for step in range(first + warmup, first + warmup + steps):
            backend.train_step(step, stage, generator)
        wall = (time.perf_counter() - t0) / steps
    events = prof.key_averages()
    scopes = sorted((e for e in events if e.key.startswith("fs/")), key=lambda e: -e.cpu_time_total)
    ops = sorted((e for e in events if not e.key.startswith("fs/") and not e.key.startswith("ProfilerStep")),
                 key=lambda e: -e.self_cpu_time_total)[:15]
    lines = [f"{steps} steps at downscale {stage.downscale:g}, crop {stage.crop or 'none'}: **{wall:.3f} s / step** "
             f"(wall, profiler on)", "", "| scope | ms / step (incl. children) | share of the step |", "| --- | --- | --- |"]
    lines += [f"| `{e.key}` | {e.cpu_time_total / 1e3 / steps:.1f} | {e.cpu_time_total / 1e6 / steps / wall:.0%} |"
              for e in scopes]
    lines += ["", "| aten operator | self ms / step | calls / step |", "| --- | --- | --- |"]
    lines += [f"| `{e.key}` | {e.self_cpu_time_total / 1e3 / steps:.1f} | {e.count / steps:.0f} |" for e in ops]
    return "\n".join(lines), wall


def profile_call(fn, *args) -> tuple[object, str, float]:
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    value = prof.runcall(fn, *args)
    wall = time.perf_counter() - t0
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(18)
    body = out.getvalue()
    body = body[body.find("   ncalls"):]
    return value, "```\n" + body.rstrip() + "\n```", wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--tag", default="")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    saved = [o for o in OmegaConf.load(args.run / ".hydra" / "overrides.yaml") if not o.startswith("hydra.")]
    conf = compose("config", [*saved, *args.overrides, "export.progress=false"])
    if conf.threads > 0:
        torch.set_num_threads(conf.threads)
    capture = segment_stage(load_stage(conf), conf, progress=False)
    backend, generator = trainable(args.run, conf, capture)
    steps_md, step_s = profile_steps(backend, generator, args.steps, args.warmup)
    fitted = make_backend(conf.backend, conf.device).load(args.run / "model.pt")
    size = size_stage(fitted, capture, conf)
    (cloud, _), export_md, export_s = profile_call(export_stage, fitted, capture, conf, size)
    _, count_md, count_s = profile_call(count_stage, cloud, capture, conf, size)
    name = conf.backend.name + (f"_{args.tag}" if args.tag else "")
    text = "\n".join([
        f"# Profile: {name}", "",
        f"Date: {date.today()}  ",
        f"Command: `python experiments/profile_run.py {' '.join(sys.argv[1:])}`  ",
        f"Machine: {torch.get_num_threads()} CPU threads, device {conf.device}. Model: `{args.run}` "
        f"({conf.backend.name}, fruit {conf.fruit.name}).", "",
        "## A training step", "", steps_md, "",
        f"## Export: {export_s:.1f} s ({len(cloud)} points; cProfile on, which slows Python-heavy code)", "", export_md, "",
        f"## Count: {count_s:.1f} s", "", count_md, ""])
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"profile_{name}.md"
    path.write_text(text)
    print(text)
    print(f"-> {path}")


if __name__ == "__main__":
    main()
