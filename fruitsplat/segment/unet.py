"""Image/mask pairs -> a small trained U-Net; images (N, H, W, 3) -> fruit probabilities (N, H, W).

Training draws random crops with kornia augmentation (flips, small rotations and scale changes, colour
jitter), weighs fruit pixels by the class balance, and shows progress. Prediction runs on overlapping
tiles so a 12-megapixel photo needs no more memory than a 256² render.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from fruitsplat.errors import ConfigError, DatasetError
from fruitsplat.io.images import plain, write_bytes_atomic
from fruitsplat.segment.config import UnetSegmentConfig, UnetTrainConfig


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                         nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """(B, 3, H, W) in [0, 1], H and W multiples of 2**depth -> (B, 1, H, W) fruit logits."""

    def __init__(self, base_channels: int = 16, depth: int = 3):
        super().__init__()
        if depth < 1 or base_channels < 1:
            raise ConfigError(f"segment.depth and segment.base_channels must be >= 1, got {depth}, {base_channels}")
        chans = [base_channels * 2**i for i in range(depth + 1)]
        self.depth = depth
        self.down = nn.ModuleList([_block(3, chans[0])] + [_block(chans[i], chans[i + 1]) for i in range(depth)])
        self.up = nn.ModuleList([nn.ConvTranspose2d(chans[i + 1], chans[i], 2, stride=2) for i in reversed(range(depth))])
        self.merge = nn.ModuleList([_block(2 * chans[i], chans[i]) for i in reversed(range(depth))])
        self.head = nn.Conv2d(chans[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x - 0.5
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        skips.pop()
        for up, merge in zip(self.up, self.merge):
            x = merge(torch.cat([skips.pop(), up(x)], 1))
        return self.head(x)


def _augmenter(crop: int):
    import kornia.augmentation as K

    return K.AugmentationSequential(
        K.RandomCrop((crop, crop)),
        K.RandomHorizontalFlip(),
        K.RandomVerticalFlip(p=0.2),
        K.RandomAffine(degrees=15.0, scale=(0.8, 1.25), p=0.5),
        K.ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.02, p=0.8),
        data_keys=["input", "mask"],
    )


def positive_weight(masks: np.ndarray, cfg: UnetTrainConfig) -> float:
    """BCE weight of fruit pixels: the configured one, else √(background / fruit) (fruit is rare)."""
    if cfg.positive_weight > 0:
        return cfg.positive_weight
    share = float(np.clip(masks.mean(), 1e-4, 0.5))
    return math.sqrt((1 - share) / share)


class UnetSegmenter:
    def __init__(self, cfg: UnetSegmentConfig, device: str | torch.device = "cpu"):
        self.cfg = replace(cfg)  # load() adopts the file's architecture: never write that into the caller's config
        self.device = torch.device(device)
        self.model = UNet(cfg.base_channels, cfg.depth).to(self.device)

    # --- training ----------------------------------------------------------------------------------
    def fit(self, images: np.ndarray, masks: np.ndarray, progress: bool = True) -> list[float]:
        """images (N, H, W, 3), masks (N, H, W) in [0, 1] -> per-step losses; trains self.model in place."""
        t = self.cfg.train
        if len(images) == 0 or images.shape[:3] != masks.shape:
            raise DatasetError(f"U-Net training: need N images (N, H, W, 3) and masks (N, H, W), got "
                               f"{images.shape} and {masks.shape}")
        crop = min(t.crop, *images.shape[1:3]) // 2**self.cfg.depth * 2**self.cfg.depth
        if crop < 2**self.cfg.depth:
            raise ConfigError(f"segment.train.crop={t.crop}: images {images.shape[1:3]} are too small for depth {self.cfg.depth}")
        gen = torch.Generator().manual_seed(t.seed)
        torch.manual_seed(t.seed)  # kornia draws its augmentation parameters from the global generator
        aug = _augmenter(crop)
        x_all = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
        y_all = torch.from_numpy(np.ascontiguousarray(masks))[:, None].float()
        pos_w = torch.tensor(positive_weight(masks, t), device=self.device)
        opt = torch.optim.AdamW(self.model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=t.lr, total_steps=t.steps, pct_start=0.1)
        self.model.train()
        losses = []
        for _ in tqdm(range(t.steps), desc="U-Net", disable=not progress):
            pick = torch.randint(len(x_all), (t.batch,), generator=gen)
            x, y = aug(x_all[pick], y_all[pick])
            x, y = x.clamp(0, 1).to(self.device), (y > 0.5).float().to(self.device)
            loss = F.binary_cross_entropy_with_logits(self.model(x), y, pos_weight=pos_w)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        self.model.eval()
        return losses

    # --- prediction --------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) in [0, 1] -> (H, W) float32 fruit probability, tile by tile."""
        self.model.eval()
        h, w = image.shape[:2]
        mult = 2**self.cfg.depth
        tile = max(mult, self.cfg.tile // mult * mult)
        overlap = min(self.cfg.overlap, tile // 2) // mult * mult  # keeps every tile start a multiple of mult
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
        # pad to whole tiles (reflect keeps the borders natural) so every tile has the model's shape
        th, tw = _cover(h, tile, overlap), _cover(w, tile, overlap)
        if th == tile == tw:  # one tile: shrink it to the image (rounded up to the model's multiple)
            th, tw = math.ceil(h / mult) * mult, math.ceil(w / mult) * mult
        if th > h or tw > w:
            x = F.pad(x, (0, tw - w, 0, th - h), mode="reflect" if th - h < h and tw - w < w else "replicate")
        if th <= tile and tw <= tile:  # a single tile
            return torch.sigmoid(self.model(x.to(self.device)))[0, 0, :h, :w].cpu().numpy()
        logit = torch.zeros(th, tw)
        weight = torch.zeros(th, tw)
        step = tile - overlap
        for y0 in _starts(th, tile, step):
            for x0 in _starts(tw, tile, step):
                out = self.model(x[..., y0 : y0 + tile, x0 : x0 + tile].to(self.device))[0, 0].cpu()
                logit[y0 : y0 + tile, x0 : x0 + tile] += out
                weight[y0 : y0 + tile, x0 : x0 + tile] += 1
        return torch.sigmoid(logit / weight)[:h, :w].numpy()

    def segment_one(self, image: np.ndarray) -> np.ndarray:
        prob = self.predict(image)
        return (prob >= self.cfg.threshold).astype(np.float32) if self.cfg.binary else prob

    # --- persistence -------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        import io

        path = Path(path)
        buf = io.BytesIO()
        torch.save({"base_channels": self.cfg.base_channels, "depth": self.cfg.depth,
                    "config": plain(self.cfg), "state": self.model.state_dict()}, buf)
        write_bytes_atomic(path, buf.getvalue())
        return path

    def load(self, path: str | Path) -> "UnetSegmenter":
        path = Path(path).expanduser()
        if not path.is_file():
            raise DatasetError(f"segment.weights={path}: no such file (a U-Net saved by fruitsplat, .pt)")
        from fruitsplat.cache import load_tensors

        blob = load_tensors(path, self.device, "a U-Net saved by fruitsplat")
        if not isinstance(blob, dict) or "state" not in blob:
            raise DatasetError(f"{path}: not a fruitsplat U-Net checkpoint (expected keys state, depth, base_channels)")
        self.model = UNet(blob["base_channels"], blob["depth"]).to(self.device)
        self.model.load_state_dict(blob["state"])
        self.model.eval()
        self.cfg.base_channels, self.cfg.depth = blob["base_channels"], blob["depth"]
        return self


def _cover(n: int, tile: int, overlap: int) -> int:
    """Smallest length >= n made of tiles of `tile` that overlap by `overlap`."""
    if n <= tile:
        return tile
    step = tile - overlap
    return tile + math.ceil((n - tile) / step) * step


def _starts(n: int, tile: int, step: int) -> list[int]:
    return list(range(0, max(n - tile, 0) + 1, step))
