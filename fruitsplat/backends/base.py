"""What every backend shares: the `Field` the exporter samples, the `Backend` the fit loop drives (with its
config fields and registry), the model frame and the image metrics."""

from __future__ import annotations

import io
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np
import torch
from omegaconf import OmegaConf

from fruitsplat.capture import ROI, Cameras, Capture
from fruitsplat.cloud import Fill
from fruitsplat.domains import at_least, fraction, knob, non_negative, random_seed
from fruitsplat.errors import ConfigError
from fruitsplat.frames import Similarity
from fruitsplat.io.images import write_bytes_atomic


class Field(ABC):
    """A trained scene, queried at points of the frame it was trained in.

    `query` must be callable on any chunk of points and give the same values however the points are
    chunked. density is the volume density σ (1 / length unit of the training frame), fruit_prob is
    P(fruit | x) in [0, 1], rgb in [0, 1]. The other methods let the exporter skip work; their defaults
    skip nothing, so a field needs only `query` to be exported correctly. `fill` says what of a fruit its export
    holds, so the counter's templates match it.
    """

    fill: ClassVar[Fill] = Fill.surface

    @abstractmethod
    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """points (M, 3) -> density (M,), fruit_prob (M,), rgb (M, 3)."""

    def prefiltered(self, spacing: float) -> "Field":
        """The field to sample on a grid of this spacing (training-frame units). Fields of discrete primitives
        (Gaussians thinner than a voxel) return a low-passed copy, so a grid cannot step over them."""
        return self

    def fruit_support(self, points: torch.Tensor, threshold: float, min_density: float) -> torch.Tensor | None:
        """(M,) bool, False only where fruit_prob < threshold or density < min_density for sure: the exporter
        queries only the points marked. None: no cheap test, query every point."""
        return None

    def support_boxes(self, threshold: float, min_density: float) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(lo, hi), (K, 3) each: boxes outside whose union no point passes both tests; the exporter walks only
        the grid bricks they meet. None: anywhere."""
        return None


class Recorder(Protocol):
    """Where training curves and images go (the rerun recorder lands with the pipeline issue)."""

    def scalar(self, name: str, step: int, value: float) -> None: ...


class NullRecorder:
    """Records nothing."""

    def scalar(self, name: str, step: int, value: float) -> None:
        return None


def resolve_device(name: str, key: str = "device") -> torch.device:
    """'auto' -> cuda when available, else cpu; anything else is passed to torch once this torch and machine have
    it (a ConfigError naming `key` and what to install or set where they do not)."""
    from fruitsplat.errors import ConfigError

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"{key}={name!r}: expected auto, cpu, cuda, cuda:N or mps") from None
    if device.type == "cuda":
        if not torch.backends.cuda.is_built():
            raise ConfigError(f"{key}={name}: this torch ({torch.__version__}) is built without CUDA; install a CUDA "
                              f"build of torch, or set {key}=cpu (or auto)")
        if not torch.cuda.is_available():
            raise ConfigError(f"{key}={name}: no CUDA GPU is usable on this machine (driver missing or "
                              f"CUDA_VISIBLE_DEVICES empty); set {key}=cpu (or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"{key}={name}: this machine has {torch.cuda.device_count()} CUDA GPU(s), numbered "
                              f"from 0")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"{key}={name}: Apple's MPS is not available on this machine; set {key}=cpu (or auto)")
    return device


@dataclass
class FitReport:
    """What the fit loop returns."""

    steps: int
    seconds: float
    final_loss: float
    times: dict  # mean seconds per step of each part a backend times ("render", "backward", ...) and "step"
    eval: dict = field(default_factory=dict)  # held-out metrics (psnr, fruit_iou) when an eval capture was given


class Kernel(str, Enum):
    """Which implementation of a backend's hot loops runs on CPU tensors."""

    auto = "auto"
    torch = "torch"
    c = "c"


@dataclass
class ScheduleStage:
    """Train at 1/downscale resolution from `from_fraction` of the steps on, on random crops of `crop` pixels
    (0: whole image)."""

    from_fraction: float = knob(0.0, fraction("a fraction of the steps in [0, 1]"))
    downscale: int = knob(1, at_least(1))
    crop: int = knob(0, at_least(0)("pixels >= 0 (0: whole views)"))


@dataclass
class FitConfig:
    """The fields of every backend config that the fit loop reads (each backend's config extends it)."""

    # keys that change how a fit runs but not the model it makes: left out of the fit cache key, and a loaded model
    # runs with the loading config's values of them (Backend.load). The very same model: eval_every and eval_views
    # (held-out renders draw no random numbers) and checkpoint_every (a resumed fit equals the uninterrupted one);
    # the same up to float rounding: the kernel switch (the compiled paths sum in float64), tested in
    # tests/test_review_holes.py
    fit_neutral: ClassVar[tuple[str, ...]] = ("eval_every", "eval_views", "checkpoint_every", "kernel")

    name: str = ""  # the registered backend that reads this config
    preset: str = ""  # which conf/backend file it came from (a label for results: splat, splat_tiny, ...)
    steps: int = knob(1000, at_least(0))  # >= 1 for a backend that trains (validate_config)
    schedule: list[ScheduleStage] = field(default_factory=lambda: [ScheduleStage()])  # the resolution schedule
    eval_every: int = knob(500, at_least(0)("an integer >= 0 (0: only at the end)"))  # steps between held-out evaluations
    eval_views: int = knob(2, at_least(1))  # held-out views rendered at each of them
    checkpoint_every: int = knob(500, at_least(0)("an integer >= 0 (0: never)"))  # steps between resumable checkpoints
    seed: int = knob(0, random_seed)
    # compiled CPU kernels: auto = where a C compiler builds them, else pure torch; torch = always the pure-torch
    # reference they are tested against; c = the compiled kernels or an error
    kernel: Kernel = Kernel.auto
    # the samplers of the trainable backends (backends/relevance.py):
    fruit_share: float = knob(0.5, fraction)  # share of the rays (NeRF) or crops (splat) drawn near fruit; 0: all uniform
    # "near fruit": within this many fruit radii (pixels, measured on the masks)
    fruit_dilate_radii: float = knob(1.0, non_negative("a number of fruit radii >= 0"))
    # where the schedule ends on crops, the fit runs more than `steps` when its last stage would otherwise draw each
    # training pixel fewer than this many times (planned_steps; 0: `steps` as given)
    full_res_passes: float = knob(0.0, non_negative("passes >= 0 (0: backend.steps as given)"))


def stage_at(schedule: list[ScheduleStage], step: int, steps: int) -> ScheduleStage:
    """The stage of the resolution schedule in force at `step` of `steps`."""
    current = schedule[0]
    for stage in schedule:
        if step >= stage.from_fraction * steps:
            current = stage
    return current


def planned_steps(cfg: FitConfig, cameras: Cameras) -> int:
    """The steps a fit on the training views of `cameras` runs: cfg.steps, or more where the schedule's last stage
    trains on crops that would draw each of its pixels fewer than cfg.full_res_passes times.

    The crops keep a step's cost the same at any image size, so at a larger image size the last stage (full
    resolution) sees less of each view: at 512² a 128-px crop is 1/16 of a view, and a fruit seen in a few views
    is barely trained on there. The other stages keep their share of the steps. A NeRF draws its rays from every
    pixel of every view and plans its rays instead (`nerf.config.planned_rays`); its full_res_passes is 0."""
    last = cfg.schedule[-1]
    if cfg.full_res_passes <= 0 or not last.crop or last.from_fraction >= 1:
        return cfg.steps
    stage = cameras.scaled(last.downscale)  # the image size that stage trains at (Capture.downscaled)
    h, w = stage.height, stage.width
    per_step = min(last.crop, h) * min(last.crop, w)
    need = cfg.full_res_passes * len(cameras) * h * w / per_step / (1 - last.from_fraction)
    return max(cfg.steps, math.ceil(need))


BACKENDS: dict[str, type["Backend"]] = {}


def register_backend(name: str):
    """Class decorator: the backend that a config with `name: <name>` builds (conf/backend/*.yaml)."""

    def add(cls: type["Backend"]) -> type["Backend"]:
        cls.name = name
        BACKENDS[name] = cls
        return cls

    return add


class Backend(ABC):
    """A trainable scene model. The fit loop (`backends.loop.fit`) owns the training run; a backend owns what
    is its own: building its model from a capture, one training step, rendering a view, the Field the
    exporter samples, and its state for checkpoints.

    Frames: `to_model` maps the capture's input frame into the model frame the backend trains in."""

    name: ClassVar[str] = ""
    config_type: ClassVar[type]
    nan_hint: ClassVar[str] = "lower the backend's learning rates"  # what to try when the loss is not finite

    def __init__(self, cfg: FitConfig | None = None, device: str | torch.device = "cpu"):
        self.cfg = cfg if cfg is not None else self.config_type()
        self.device = torch.device(device)
        self.to_model: Similarity | None = None
        self.step = 0  # steps done

    # --- what a backend implements -----------------------------------------------------------------
    @abstractmethod
    def build(self, capture: Capture, generator: torch.Generator) -> None:
        """A fresh model for `capture` (its working frame); sets `to_model`."""

    @abstractmethod
    def prepare(self, capture: Capture) -> None:
        """The training data of `capture` in the backend's form, after build() or a resume. It must not draw
        from the loop's generator, so that a resumed fit sees what an uninterrupted one saw."""

    @abstractmethod
    def train_step(self, step: int, stage: ScheduleStage, generator: torch.Generator) -> dict[str, float]:
        """One optimisation step (loss, backward, update) at resolution `stage` -> {"loss": ..., and any other
        figure worth a curve}; keys "seconds/<part>" are timings the loop averages."""

    @abstractmethod
    def learning_rates(self) -> list[tuple[dict, float]]:
        """(optimizer param group, factor its learning rate falls by over the fit): the loop's decay schedule."""

    @abstractmethod
    def render(self, cameras: Cameras, i: int, world: bool = True) -> dict[str, np.ndarray]:
        """One view -> rgb (H, W, 3), fruit (H, W) probability, depth (H, W) along the optical axis in world units
        (as the synthetic depth maps), alpha (H, W). `cameras` are in the input world frame (world=True) or
        already in the model frame."""

    @abstractmethod
    def field(self, capture: Capture) -> tuple[Field, ROI, Similarity]:
        """(field, ROI in the model frame, model -> the capture's working frame) for `export_fruit_cloud`."""

    @abstractmethod
    def state_dict(self, training: bool) -> dict:
        """The model's tensors; with `training`, also what resuming needs (optimizer moments, strategy state)."""

    @abstractmethod
    def load_state_dict(self, state: dict, training: bool) -> None:
        """The inverse of state_dict (self.cfg and self.to_model are already restored)."""

    def plan(self, cameras: Cameras) -> FitConfig:
        """self.cfg as a fresh fit on the training views `cameras` runs it: by default with `planned_steps`."""
        return replace(self.cfg, steps=planned_steps(self.cfg, cameras))

    def finish(self) -> None:
        """Called once when the last step is done (e.g. a final cache for rendering)."""

    def write_extras(self, out_dir: Path) -> list[Path]:
        """Files of this backend's own format for a run folder (e.g. a 3DGS PLY); none by default."""
        return []

    # --- shared ------------------------------------------------------------------------------------
    def modelled_roi(self, roi: ROI) -> ROI:
        """The box this backend models around `roi`, the ROI it was fitted on (in roi's frame): past the ROI's
        faces its field still holds what the views showed. The ROI itself unless a backend says more."""
        return roi

    def evaluate(self, capture: Capture, limit: int | None = None) -> dict[str, float]:
        """Mean PSNR and fruit-mask IoU over (up to `limit`) views of a capture in the input world frame."""
        return evaluate_views(self.render, capture, limit)

    def save(self, path: str | Path, rng: dict | None = None) -> Path:
        """The model (with `rng`, the loop's generator states: a resumable checkpoint) -> `path`, atomically."""
        state = {"backend": self.name,
                 "config": OmegaConf.to_container(OmegaConf.structured(self.cfg), enum_to_str=True),
                 "step": self.step, "to_model": self.to_model.matrix().tolist(),
                 "model": self.state_dict(training=rng is not None)}
        if rng is not None:
            state["rng"] = rng
        buffer = io.BytesIO()
        torch.save(state, buffer)
        write_bytes_atomic(Path(path), buffer.getvalue())
        return Path(path)

    def load(self, path: str | Path) -> "Backend":
        """A saved model (finished or a checkpoint), ready to render and export."""
        self._restore(path, training=False)
        return self

    def resume_from(self, path: str | Path) -> dict:
        """A resumable checkpoint with all it needs to go on training; returns the fit loop's generator states."""
        state = self._restore(path, training=True)
        if "rng" not in state:
            raise ConfigError(f"{path}: a finished model, not a resumable checkpoint")
        return state["rng"]

    def _restore(self, path: str | Path, training: bool) -> dict:
        from fruitsplat.cache import load_tensors

        state = load_tensors(Path(path), self.device, "a fruitsplat model (model.pt or a fit checkpoint)")
        if state.get("backend") != self.name:
            raise ConfigError(f"{path}: a {state.get('backend') or 'older'} checkpoint, not one of backend={self.name}")
        saved = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(self.config_type), state["config"]))
        # the fit is the saved one; how this process runs it is this backend's own config
        self.cfg = replace(saved, **{k: getattr(self.cfg, k) for k in self.cfg.fit_neutral})
        self.to_model = Similarity.from_matrix(np.asarray(state["to_model"]))
        self.step = state["step"]
        self.load_state_dict(state["model"], training)
        return state


def evaluate_views(render, capture: Capture, limit: int | None = None) -> dict[str, float]:
    """Mean PSNR and fruit-mask IoU of `render(cameras, i) -> {"rgb", "fruit", ...}` over (up to `limit`)
    views of a capture, compared in the input world frame."""
    cap = capture.transformed(capture.to_input)
    views = range(len(cap)) if limit is None else range(min(limit, len(cap)))
    ps, ious = [], []
    for i in views:
        r = render(cap.cameras, i)
        ps.append(psnr(torch.from_numpy(r["rgb"]), torch.from_numpy(cap.image(i))))
        if cap.masks is not None:
            ious.append(mask_iou(torch.from_numpy(r["fruit"]), torch.from_numpy(cap.masks[i])))
    out = {"psnr": float(np.mean(ps))}
    if ious:
        out["fruit_iou"] = float(np.mean(ious))
    return out


def modelled_box(roi: ROI, scale: float, below: float) -> tuple[np.ndarray, np.ndarray]:
    """The ROI grown by `scale` sideways and down by `below` ROI heights (the ground under the tree)."""
    half = roi.size / 2 * scale
    lo, hi = roi.centre - half, roi.centre + half
    lo[2] = min(lo[2], roi.lo[2] - below * roi.size[2])
    return lo, hi


def model_frame(roi: ROI) -> Similarity:
    """World -> model: ROI centre to the origin, largest ROI half-extent to 1."""
    scale = 2.0 / float(max(roi.size))
    return Similarity(scale, np.eye(3), -scale * roi.centre)


def model_frame_of(capture) -> Similarity:
    """Input frame -> model frame for a capture in its working frame: the model frame is centred and scaled on
    the capture's ROI, which is axis-aligned in the working frame (canonical or input, see fruitsplat.orient)."""
    return model_frame(capture.roi).compose(capture.to_input.inverse())


def working_to_model(to_model: Similarity, capture) -> Similarity:
    """The capture's working frame -> the model frame, for a backend whose `to_model` maps the input frame."""
    return to_model.compose(capture.to_input)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((pred - target) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def mask_iou(prob: torch.Tensor, target: torch.Tensor, threshold: float = 0.5) -> float:
    p, t = prob > threshold, target > 0.5
    union = (p | t).sum()
    return float((p & t).sum() / union) if union > 0 else 1.0
