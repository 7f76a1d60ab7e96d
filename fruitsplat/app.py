"""Hydra entry point: composed config -> the pipeline's stages; `fruitsplat` and `python -m fruitsplat`."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from fruitsplat.cache import configure_locks
from fruitsplat.capture import Capture
from fruitsplat.config import conf_dir, register_configs
from fruitsplat.errors import FruitsplatError
from fruitsplat.validate import validate_config


def summarize(capture: Capture) -> str:
    """A few lines a user reads to check the data loaded as intended."""
    lo, hi = capture.roi.lo, capture.roi.hi
    coverage = capture.mask_coverage()
    lines = [
        f"dataset      {capture.source.path} ({capture.source.format})",
        f"views        {len(capture)} at {capture.width}x{capture.height} px",
        f"focal        {capture.cameras.fx.mean():.1f} px (mean fx)",
        "masks        " + ("none" if coverage is None else f"{100 * coverage:.2f}% fruit pixels (mean over views)"),
        f"roi          [{lo[0]:.3g}, {lo[1]:.3g}, {lo[2]:.3g}] .. [{hi[0]:.3g}, {hi[1]:.3g}, {hi[2]:.3g}]"
        f" (from {capture.source.roi or 'estimate'})",
    ]
    frame = capture.source.frame
    if frame is not None:
        angle = frame["ground_angle_deg"]
        lines.append(f"frame        canonical: z up from the {frame['up_from']}"
                     + ("" if angle is None else f" ({angle:.1f}° from the cameras' mean up)")
                     + ", origin at the look-at point, unit = median camera distance")
    else:
        lines.append("frame        the input's")
    if capture.points is not None:
        lines.append(f"sparse pts   {len(capture.points)}")
    if capture.fruit is not None:
        lines.append(f"fruit        {capture.fruit.name} ({capture.fruit.shape}, radius {capture.fruit.radius})")
    if capture.truth is not None:
        t = capture.truth
        lines.append(f"truth        {int((t.on_tree & t.in_roi).sum())} fruit on the tree in the ROI, {len(t.ids)} in all")
    return "\n".join(lines)


def run(cfg: DictConfig, out_dir: Path | None = None) -> dict:
    """Run the configured stages into `out_dir` (default: the Hydra run directory)."""
    import torch

    from fruitsplat.pipeline import clear_run_folder, load_stage, run_pipeline, segment_scores, segment_stage, summary

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    conf = OmegaConf.to_object(cfg)
    validate_config(conf)
    from fruitsplat.backends.base import resolve_device

    configure_locks(conf.lock_wait_s)
    resolve_device(conf.device)  # a device this torch lacks: one line now, not a traceback in the fit
    if out_dir is None:
        from hydra.core.hydra_config import HydraConfig

        out_dir = Path(HydraConfig.get().runtime.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    clear_run_folder(out_dir)  # before the recorder opens run.rrd; also for stop_after, whose folder holds no result
    from fruitsplat.io.images import write_bytes_atomic

    write_bytes_atomic(out_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True).encode())
    if conf.stop_after is not None and conf.stop_after.value == "data":
        capture = load_stage(conf)
        print(summarize(capture))
        return {"capture": capture}
    if conf.stop_after is not None and conf.stop_after.value == "segment":
        dataset = load_stage(conf)
        capture = segment_stage(dataset, conf)
        print(summarize(capture))
        scores = segment_scores(dataset, capture)
        if scores:
            print("mask IoU     " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()) + " (vs the dataset's masks)")
        return {"capture": capture}
    recorder = None
    if conf.record:
        from fruitsplat.record import RunRecorder  # rerun is imported only here

        recorder = RunRecorder(out_dir / "run.rrd", images=conf.record_images)
    try:
        result = run_pipeline(conf, out_dir, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    print(summarize(result.capture))
    print(summary(result))
    return {"capture": result.capture, "result": result}


register_configs()


@hydra.main(version_base=None, config_path=str(conf_dir()), config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    if OmegaConf.select(cfg, "row.tree") is not None:
        with tree_job_failures():
            run(cfg)
        return
    with one_line_errors():
        run(cfg)


@contextlib.contextmanager
def tree_job_failures():
    """One tree's job of fruitsplat-row: its error is the usual one line, and failed.json in its folder, and the
    multirun goes on with the other trees."""
    try:
        with one_line_errors():
            yield
    except SystemExit as e:
        if e.code in (0, None):
            return
        if e.code == 130:  # Ctrl-C stops the whole row
            raise
        from hydra.core.hydra_config import HydraConfig

        from fruitsplat.io.images import write_json

        out_dir = Path(HydraConfig.get().runtime.output_dir)
        write_json(out_dir / "failed.json", {"error": _LAST_ERROR.get("message"), "status": e.code})


@contextlib.contextmanager
def one_line_errors():
    """The command line's error handling: a problem with the input or the config (FruitsplatError, a missing key,
    a file that cannot be read or written) is one line and exit status 2; Ctrl-C is one line and 130 (the same
    command resumes); anything else is a bug of ours, one line and status 1, its traceback only in the log."""
    try:
        yield
    except MissingMandatoryValue as e:
        _fail(f"config key '{e.full_key}' is required; set it on the command line, e.g. {e.full_key}=...")
    except FruitsplatError as e:
        _fail(str(e))
    except OSError as e:  # disk full, permission denied, a path that is a file: the user's to fix
        _fail(f"{e.filename or ''}{': ' if e.filename else ''}{e.strerror or e}")
    except KeyboardInterrupt:
        _fail("interrupted; run the same command again to resume the fit from its last checkpoint", status=130)
    except Exception as e:  # noqa: BLE001  (the last resort: never a traceback on the terminal)
        _fail(f"internal error ({type(e).__name__}: {e}); the traceback is in {_log_traceback()}, please report it",
              status=1)


def _log_traceback() -> str:
    """The exception being handled, with its traceback, into the log files only (Hydra's console handler writes to
    stdout, the terminal): the run's log where it has one, else a file of its own. Returns where it went."""
    record = logging.LogRecord("fruitsplat", logging.ERROR, __file__, 0, "internal error", None, sys.exc_info())
    handlers = [*logging.getLogger().handlers, *logging.getLogger("fruitsplat").handlers]
    files = [h for h in handlers if isinstance(h, logging.FileHandler) and h.baseFilename != os.devnull]
    for handler in files:
        handler.handle(record)
    if files:
        return files[0].baseFilename
    import tempfile
    import traceback

    fd, path = tempfile.mkstemp(prefix="fruitsplat-traceback-", suffix=".log")
    with os.fdopen(fd, "w") as f:
        f.write(traceback.format_exc())
    return path


_LAST_ERROR: dict = {}  # the last error line _fail printed, for a row's tree job to record


def _fail(message: str, status: int = 2) -> None:
    """One clear line on stderr (and in the run's log file) instead of a traceback."""
    _LAST_ERROR["message"] = message
    logging.getLogger("fruitsplat").debug("error: %s", message)
    print(f"fruitsplat: error: {message}", file=sys.stderr)
    sys.exit(status)


def main() -> None:
    _hydra_main()


@hydra.main(version_base=None, config_path=str(conf_dir()), config_name="synth")
def _hydra_synth(cfg: DictConfig) -> None:
    from fruitsplat.synth.dataset import generate

    with one_line_errors():
        conf = OmegaConf.to_object(cfg)
        validate_config(conf)
        configure_locks(conf.lock_wait_s)
        report = generate(conf.scene, conf.cameras, conf.render, Path(conf.out), overwrite=conf.overwrite)
    print(
        f"wrote {report.path}: {report.n_fruit_truth} fruit on the tree in the ROI, {report.n_distractors} distractors; "
        f"{100 * report.visible_3plus:.1f}% seen in >= 3 views, {report.mean_fruit_px:.1f} px per seen fruit; "
        f"{report.render_seconds:.1f} s"
    )


def synth_main() -> None:
    """`fruitsplat-synth`: generate one synthetic dataset (see conf/synth.yaml)."""
    _hydra_synth()
