"""A Backend and a Capture -> the fitted backend and a FitReport: the one training loop of every backend.

The loop owns what is not a backend's own: threads, seeding, the progress bar, the learning-rate decay, the
resolution schedule, the NaN guard, held-out evaluation, checkpoints and resume. A checkpoint holds the
generator states next to the model, the optimizer moments and the backend's strategy state, and is written
only between steps (Ctrl-C is deferred to the end of the step in progress), so a resumed fit is the fit it
would have been without the interruption.
"""

from __future__ import annotations

import math
import signal
import threading
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import torch
from tqdm import tqdm

from fruitsplat.backends.base import Backend, FitReport, NullRecorder, Recorder, stage_at
from fruitsplat.capture import Capture

LOG_EVERY = 50  # steps between figures on the progress bar and in the recording (the loss goes every step)


def fit(backend: Backend, capture: Capture, recorder: Recorder | None = None, eval_capture: Capture | None = None,
        resume: str | Path | None = None, progress: bool = True, checkpoint: str | Path | None = None) -> FitReport:
    """Train `backend` on `capture` (working frame) as planned for its views (`Backend.plan`), from scratch or from
    the resumable checkpoint `resume`. With `checkpoint`, one is written there every cfg.checkpoint_every steps
    and when the run is interrupted (Ctrl-C), which then still raises KeyboardInterrupt."""
    recorder = recorder or NullRecorder()
    warn_about_masks(backend, capture)
    generator = torch.Generator().manual_seed(backend.cfg.seed)
    torch.manual_seed(backend.cfg.seed)
    if resume is not None:
        rng = backend.resume_from(resume)
        generator.set_state(rng["generator"])
        torch.set_rng_state(rng["torch"])
    else:
        # planned for a fresh fit only: a resumed one keeps what its checkpoint's config planned
        backend.cfg = backend.plan(capture.cameras)
        backend.build(capture, generator)
    cfg = backend.cfg
    backend.prepare(capture)
    for group, _ in backend.learning_rates():
        group.setdefault("initial_lr", group["lr"])

    def rng_state() -> dict:
        return {"generator": generator.get_state(), "torch": torch.get_rng_state()}

    start, first_step = time.perf_counter(), backend.step
    seconds: dict[str, float] = {}
    loss, saved_at = math.nan, None
    bar = tqdm(total=cfg.steps, initial=backend.step, desc=f"fit {backend.name}", unit="step",
               disable=not progress or cfg.steps == 0)
    with deferred_interrupt() as interrupted:
        for step in range(backend.step, cfg.steps):
            for group, final in backend.learning_rates():
                group["lr"] = group["initial_lr"] * final ** (step / cfg.steps)
            t0 = time.perf_counter()
            logs = backend.train_step(step, stage_at(cfg.schedule, step, cfg.steps), generator)
            seconds["step"] = seconds.get("step", 0.0) + time.perf_counter() - t0
            loss = logs["loss"]
            if not math.isfinite(loss):
                raise FloatingPointError(f"{backend.name}: loss became {loss} at step {step}; {backend.nan_hint}")
            backend.step = step + 1
            for key, value in logs.items():
                if key.startswith("seconds/"):
                    seconds[key[8:]] = seconds.get(key[8:], 0.0) + value
            recorder.scalar("train/loss", step, loss)
            if step % LOG_EVERY == 0:
                figures = {k: v for k, v in logs.items() if k != "loss" and not k.startswith("seconds/")}
                for key, value in figures.items():
                    recorder.scalar(f"train/{key}", step, value)
                bar.set_postfix(loss=f"{loss:.4f}", **{k: f"{v:.4g}" for k, v in figures.items()})
            if eval_capture is not None and cfg.eval_every > 0 and backend.step % cfg.eval_every == 0:
                for key, value in backend.evaluate(eval_capture, limit=cfg.eval_views).items():
                    recorder.scalar(f"eval/{key}", step, value)
            if checkpoint is not None and cfg.checkpoint_every > 0 and backend.step % cfg.checkpoint_every == 0:
                backend.save(checkpoint, rng_state())
                saved_at = backend.step
            bar.update(1)
            if interrupted() and backend.step < cfg.steps:
                bar.close()
                if checkpoint is not None:
                    if saved_at != backend.step:
                        backend.save(checkpoint, rng_state())
                    print(f"{backend.name}: interrupted at step {backend.step}; resumable checkpoint in {checkpoint}")
                raise KeyboardInterrupt
    bar.close()
    backend.finish()
    times = {k: v / max(backend.step - first_step, 1) for k, v in seconds.items()}
    report = FitReport(cfg.steps, time.perf_counter() - start, loss, times)
    if eval_capture is not None:
        report.eval = backend.evaluate(eval_capture)
    return report


# masks whose brightest pixel is below this say "probably not fruit" everywhere: no fruit would be exported
FAINT_MASK_PEAK = 0.5


def warn_about_masks(backend: Backend, capture: Capture) -> None:
    if capture.masks is None:
        warnings.warn(f"{backend.name}: the capture has no fruit masks; training colour only, nothing will read as "
                      "fruit and the count will be 0", stacklevel=3)
    elif capture.masks.max() <= 0:
        warnings.warn(f"{backend.name}: the fruit masks contain no fruit pixels at all; the count will be 0", stacklevel=3)
    elif capture.masks.max() < FAINT_MASK_PEAK:
        warnings.warn(f"{backend.name}: the fruit masks peak at {capture.masks.max():.3f}, where fruit reads as 1; are "
                      "they a label map or a probability scaled down? the count will be near 0", stacklevel=3)


@contextmanager
def deferred_interrupt():
    """Within the block, Ctrl-C (SIGINT) only sets a flag, read through the yielded function: the loop stops
    between steps, where its state is whole. A second Ctrl-C interrupts at once. Off the main thread, where
    signals cannot be caught, Ctrl-C behaves as usual."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    pressed = []

    def handler(signum, frame):
        if pressed:
            raise KeyboardInterrupt
        pressed.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(pressed)
    finally:
        signal.signal(signal.SIGINT, previous)
