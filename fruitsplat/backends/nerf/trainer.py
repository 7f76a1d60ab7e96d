"""Capture -> trained NerfField: normalisation into a model frame, ray batches, the training loop, checkpoints.

The model frame puts the ROI's centre at the origin and its largest half-extent at 1; the capture's
`to_input` keeps the way back, so exports land in the input world frame.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from fruitsplat.backends.base import (FitReport, NullRecorder, Recorder, evaluate_views, model_frame_of, modelled_box,
                                     psnr, working_to_model)
from fruitsplat.backends.nerf.config import NerfConfig
from fruitsplat.backends.nerf.field import NerfField
from fruitsplat.capture import ROI, Cameras, Capture
from fruitsplat.frames import Similarity


def capture_rays(cameras: Cameras) -> tuple[torch.Tensor, torch.Tensor]:
    """All pixel rays of all views, (N*H*W, 3) origins and directions, float32."""
    o, d = zip(*(cameras.rays(i) for i in range(len(cameras))))
    return torch.from_numpy(np.concatenate(o)).float(), torch.from_numpy(np.concatenate(d)).float()


@dataclass
class StepTimes:
    """Seconds spent per part of a training step, summed over the run."""

    sampling: float = 0.0
    forward: float = 0.0
    backward: float = 0.0
    steps: int = 0

    def per_step(self) -> dict:
        n = max(self.steps, 1)
        return {"sampling": self.sampling / n, "forward": self.forward / n, "backward": self.backward / n}


class NerfBackend:
    """Semantic NeRF backend: fit(capture) -> field; render(cameras, i); save/load."""

    def __init__(self, cfg: NerfConfig | None = None, device: str | torch.device = "cpu"):
        self.cfg = cfg or NerfConfig()
        self.device = torch.device(device)
        self.field: NerfField | None = None
        self.to_model: Similarity | None = None
        self.occupancy: torch.Tensor | None = None
        self.step = 0

    # --- set-up --------------------------------------------------------------------------------
    def _build(self, capture: Capture) -> None:
        self.to_model = model_frame_of(capture)
        roi = capture.roi.transformed(working_to_model(self.to_model, capture))
        lo, hi = (torch.from_numpy(v) for v in modelled_box(roi, self.cfg.box_scale, self.cfg.box_below))
        self.field = NerfField(self.cfg, lo, hi).to(self.device)

    def _optimizer(self) -> torch.optim.Optimizer:
        f = self.field
        grids = [f.density.table, f.base_rgb.table, f.fruit.table] + ([f.color.table] if f.feat_channels else []) \
            + ([f.outer_density.table, f.outer_rgb.table] if self.cfg.outer_res else [])
        heads = (f.color_mlp, f.fruit_mlp, f.background) if f.feat_channels else (f.fruit_mlp, f.background)
        mlps = [p for m in heads for p in m.parameters()]
        groups = [{"params": grids, "lr": self.cfg.lr_grid}, {"params": mlps, "lr": self.cfg.lr_mlp}]
        try:  # fused Adam is ~5x faster on CPU for grids of millions of parameters
            return torch.optim.Adam(groups, betas=(0.9, 0.99), fused=True)
        except (RuntimeError, TypeError):
            return torch.optim.Adam(groups, betas=(0.9, 0.99))

    # --- training ------------------------------------------------------------------------------
    def fit(self, capture: Capture, recorder: Recorder | None = None, eval_capture: Capture | None = None,
            resume: str | Path | None = None, progress: bool = True,
            checkpoint: str | Path | None = None) -> FitReport:
        """Train on `capture`; with `checkpoint`, a resumable checkpoint is written there every
        cfg.checkpoint_every steps and when the run is interrupted (Ctrl-C)."""
        cfg = self.cfg
        recorder = recorder or NullRecorder()
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)
        masks = capture.masks
        if masks is None:
            warnings.warn("nerf: the capture has no fruit masks; training colour only, the fruit head stays untrained "
                          "(every point will read as not-fruit)", stacklevel=2)
        elif masks.max() <= 0:
            warnings.warn("nerf: the fruit masks contain no fruit pixels at all; the fruit head will learn 'no fruit' "
                          "everywhere and the count will be 0", stacklevel=2)
        if resume is not None:
            self.load(resume, optimizer=True)
        else:
            seeded = (cfg.sfm_init_alpha > 0 and capture.points is not None
                      and int(capture.roi.contains(capture.points).sum()) >= cfg.sfm_init_min_points)
            if not seeded:  # nothing marks where matter is: start from fog (the saved config keeps the choice)
                self.cfg = cfg = dataclasses.replace(cfg, init_alpha=cfg.init_alpha_unseeded)
            self._build(capture)
            if seeded:
                pts = torch.from_numpy(working_to_model(self.to_model, capture).apply_points(capture.points)).float()
                self.field.seed_density(pts, cfg.sfm_init_alpha, cfg.sfm_init_dilate)
        opt = self._optimizer()
        if resume is not None and getattr(self, "_opt_state", None):
            opt.load_state_dict(self._opt_state)
        model_cap = capture.transformed(working_to_model(self.to_model, capture))
        origins, dirs = capture_rays(model_cap.cameras)
        colours = torch.from_numpy(model_cap.float_images().reshape(-1, 3))
        targets = torch.from_numpy(masks.reshape(-1)).float() if masks is not None else None
        times = StepTimes()
        start = time.perf_counter()
        bar = tqdm(range(self.step, cfg.steps), desc="fit nerf", unit="step", disable=not progress,
                   initial=self.step, total=cfg.steps)
        try:
            self._train(bar, opt, gen, origins, dirs, colours, targets, recorder, eval_capture, times, checkpoint)
        except KeyboardInterrupt:
            if checkpoint is not None:
                self.save(checkpoint, opt)
                print(f"nerf: interrupted at step {self.step}; resumable checkpoint in {checkpoint}")
            raise
        bar.close()
        self._opt = opt
        self.step = cfg.steps
        self.occupancy = self.field.occupancy_grid()
        report = FitReport(cfg.steps, time.perf_counter() - start, self._last_loss, times)
        if eval_capture is not None:
            report.eval = self.evaluate(eval_capture)
        return report

    def _train(self, bar, opt, gen, origins, dirs, colours, targets, recorder, eval_capture, times, checkpoint):
        cfg = self.cfg
        n_rays = len(origins)
        decay = cfg.lr_decay ** (1 / max(cfg.steps, 1))
        base_lrs = [g.get("initial_lr", g["lr"]) for g in opt.param_groups]
        for g, lr in zip(opt.param_groups, base_lrs):
            g["initial_lr"] = lr
        self._last_loss = math.nan
        for step in bar:
            self.step = step
            if step >= cfg.occupancy_warmup and (step - cfg.occupancy_warmup) % cfg.occupancy_every == 0:
                self.occupancy = self.field.occupancy_grid()
            t0 = time.perf_counter()
            idx = torch.randint(n_rays, (cfg.rays_per_step,), generator=gen)
            o, d, c = origins[idx].to(self.device), dirs[idx].to(self.device), colours[idx].to(self.device)
            t1 = time.perf_counter()
            out = self.field.render(o, d, self.occupancy, randomise=True, generator=None)
            loss = F.mse_loss(out["rgb"], c)
            if targets is not None:
                m = targets[idx].to(self.device)
                loss = loss + cfg.fruit_weight * F.binary_cross_entropy_with_logits(out["fruit_logit"], m)
            loss = loss + cfg.distortion_weight * out["distortion"].mean()
            if cfg.tv_weight > 0 and step % cfg.tv_every == 0:
                loss = loss + cfg.tv_weight * self.field.density.total_variation()
            t2 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for g, lr in zip(opt.param_groups, base_lrs):
                g["lr"] = lr * decay ** (step + 1)
            t3 = time.perf_counter()
            times.sampling += t1 - t0
            times.forward += t2 - t1
            times.backward += t3 - t2
            times.steps += 1
            loss_value = self._last_loss = float(loss.detach())
            if not math.isfinite(loss_value):
                raise FloatingPointError(f"nerf: loss became {loss_value} at step {step}; lower backend.lr_grid")
            recorder.scalar("train/loss", step, loss_value)
            if step % 50 == 0:
                batch_psnr = psnr(out["rgb"].detach(), c)
                recorder.scalar("train/psnr", step, batch_psnr)
                bar.set_postfix(loss=f"{loss_value:.4f}", psnr=f"{batch_psnr:.1f}")
            if eval_capture is not None and cfg.eval_every > 0 and (step + 1) % cfg.eval_every == 0:
                metrics = self.evaluate(eval_capture, limit=cfg.eval_views)
                for k, v in metrics.items():
                    recorder.scalar(f"eval/{k}", step, v)
            if checkpoint is not None and cfg.checkpoint_every > 0 and (step + 1) % cfg.checkpoint_every == 0:
                self.step = step + 1
                self.save(checkpoint, opt)

    # --- rendering and evaluation --------------------------------------------------------------
    @torch.no_grad()
    def render(self, cameras: Cameras, i: int, world: bool = True) -> dict[str, np.ndarray]:
        """One view -> rgb (H, W, 3), fruit (H, W) probability, depth (H, W) in world units, alpha (H, W).

        `cameras` are in the input world frame (world=True) or already in the model frame."""
        cams = cameras.transformed(self.to_model) if world else cameras
        o, d = (torch.from_numpy(a).float() for a in cams.rays(i))
        parts = [self.field.render(oc.to(self.device), dc.to(self.device), self.occupancy, randomise=False)
                 for oc, dc in zip(o.split(self.cfg.chunk_rays), d.split(self.cfg.chunk_rays))]
        h, w = cams.height, cams.width
        out = {k: torch.cat([p[k] for p in parts]).cpu().numpy() for k in ("rgb", "fruit_prob", "depth", "alpha")}
        return {"rgb": out["rgb"].reshape(h, w, 3), "fruit": out["fruit_prob"].reshape(h, w),
                "depth": out["depth"].reshape(h, w) / self.to_model.scale, "alpha": out["alpha"].reshape(h, w)}

    def evaluate(self, capture: Capture, limit: int | None = None) -> dict[str, float]:
        """Mean PSNR and fruit-mask IoU over (up to `limit`) views of a capture in the input world frame."""
        return evaluate_views(self.render, capture, limit)

    # --- the Field the exporter samples --------------------------------------------------------
    def export_inputs(self, capture: Capture) -> tuple[NerfField, ROI, Similarity]:
        """(field, ROI in the model frame, model -> the capture's working frame) for `export_fruit_cloud`."""
        to_model = working_to_model(self.to_model, capture)
        return self.field, capture.roi.transformed(to_model), to_model.inverse()

    # --- checkpoints ---------------------------------------------------------------------------
    def save(self, path: str | Path, optimizer: torch.optim.Optimizer | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {"config": asdict(self.cfg), "state": self.field.state_dict(), "step": self.step,
                 "to_model": self.to_model.matrix().tolist(), "occupancy": self.occupancy}
        optimizer = optimizer or getattr(self, "_opt", None)
        if optimizer is not None:
            state["optimizer"] = optimizer.state_dict()
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(state, tmp)
        tmp.replace(path)
        return path

    def load(self, path: str | Path, optimizer: bool = False) -> "NerfBackend":
        state = torch.load(Path(path), map_location=self.device, weights_only=False)
        self.cfg = NerfConfig(**state["config"])
        self.to_model = Similarity.from_matrix(np.asarray(state["to_model"]))
        box_lo, box_hi = state["state"]["box_lo"], state["state"]["box_hi"]
        self.field = NerfField(self.cfg, box_lo.cpu(), box_hi.cpu()).to(self.device)
        self.field.load_state_dict(state["state"])
        self.occupancy = state["occupancy"]
        self.step = state["step"]
        self._opt_state = state.get("optimizer") if optimizer else None
        return self
