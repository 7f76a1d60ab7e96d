"""The segmentation stage: a Capture and a segmenter config -> the Capture with that segmenter's masks.

Computed masks are written once per dataset, next to it, in the FruitNeRF layout
(`<dataset>/semantics_<name>_<key>/<image stem>.png` plus `segmenter.json` with the config), and
reused when the same segmenter config meets the same images again. `segment=files
segment.path=<that folder>` reads them back anywhere.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm.auto import tqdm

from fruitsplat.capture import Capture
from fruitsplat.errors import ConfigError, DatasetError
from fruitsplat.io.images import MASK_SUFFIXES, conform_mask, plain, read_mask, share_as_umask, write_json, write_mask
from fruitsplat.segment.config import SEGMENTERS, SegmentConfig



@dataclass
class TrainingData:
    """Where a U-Net's training pairs come from: `load()` -> images (N, H, W, 3), masks (N, H, W); `key`
    names that source in the weights cache (another scene preset or folder trains another U-Net)."""

    key: str
    load: Callable[[], tuple[np.ndarray, np.ndarray]]


def mask_stem(name: str) -> str:
    """The image's name relative to its folder, without suffix: masks are <stem>.png in the mask folder."""
    return str(Path(name).with_suffix(""))


SEGMENTERS_BUILT: dict[str, Callable[..., object]] = {}


def register_segmenter(name: str):
    """Function decorator: how `segment=<name>` is built, (cfg, fruit, device, training_data, weights_cache,
    progress) -> an object with `segment_one(image (H, W, 3)) -> (H, W)`."""

    def add(build: Callable[..., object]) -> Callable[..., object]:
        SEGMENTERS_BUILT[name] = build
        return build

    return add


def make_segmenter(cfg: SegmentConfig, fruit=None, device: str = "cpu", training_data: TrainingData | None = None,
                   weights_cache: Path | None = None, progress: bool = True):
    """The computing segmenter `cfg.name` names (gt and files read masks instead; see segment_capture)."""
    build = SEGMENTERS_BUILT.get(cfg.name)
    if build is None:
        raise ConfigError(f"segment.name={cfg.name!r} has no segmenter; valid: {', '.join(SEGMENTERS)}")
    return build(cfg, fruit, device, training_data, weights_cache, progress)


@register_segmenter("color")
def _colour_segmenter(cfg, fruit, device, training_data, weights_cache, progress):
    from fruitsplat.segment.color import ColorSegmenter

    if fruit is None:
        raise ConfigError("segment=color needs the fruit preset (fruit.colour)")
    return ColorSegmenter(cfg, fruit.colour)


@register_segmenter("unet")
def _unet_segmenter(cfg, fruit, device, training_data, weights_cache, progress):
    """Loaded from segment.weights, else trained on `training_data` once and kept in `weights_cache` by its config."""
    from fruitsplat.segment.unet import UnetSegmenter

    seg = UnetSegmenter(cfg, device)
    if cfg.weights:
        return seg.load(cfg.weights)
    if training_data is None:
        raise ConfigError("segment=unet has no segment.weights and no training data: set segment.weights=FILE.pt "
                          "or segment.train.source=synthetic|folder")
    trained_on = {k: v for k, v in plain(cfg).items() if k not in ("weights", "cache")}
    from fruitsplat.cache import code_version, digest

    key = digest(trained_on, training_data.key, code_version("fruitsplat.segment"))[:12]
    cached = weights_cache / f"unet-{key}.pt" if weights_cache is not None else None
    if cached is not None and cached.is_file():
        return seg.load(cached)
    images, masks = training_data.load()
    losses = seg.fit(images, masks, progress=progress)
    if not np.isfinite(losses[-1]):
        raise FloatingPointError(f"U-Net training diverged (loss {losses[-1]}); lower segment.train.lr")
    if cached is not None:
        seg.save(cached)
    return seg


@register_segmenter("grounded_sam")
def _grounded_sam_segmenter(cfg, fruit, device, training_data, weights_cache, progress):
    from fruitsplat.segment.grounded_sam import GroundedSamSegmenter

    return GroundedSamSegmenter(cfg, getattr(fruit, "prompt", ""), device)


def mask_folder(path: str, dataset_root: str | Path | None) -> Path:
    """segment.path as configured -> the folder: relative paths are from the dataset's root."""
    folder = Path(path).expanduser()
    return folder if folder.is_absolute() or not dataset_root else Path(dataset_root) / folder


def read_mask_folder(folder: Path, capture: Capture) -> np.ndarray:
    """(N, H, W) masks `<stem>.png|jpg` for every image of the capture; names every image without one."""
    if not folder.is_dir():
        raise DatasetError(f"segment.path={folder}: mask folder not found")
    masks, missing = [], []
    for name in capture.names:
        stem = mask_stem(name)
        # the image's relative path first, then its bare file name (a flat mask folder)
        candidates = [folder / (base + suffix) for base in (stem, Path(stem).name) for suffix in MASK_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            missing.append(name)
            continue
        geometry = capture.source.image_geometry.get(name)
        mask, note = conform_mask(read_mask(found), geometry, (capture.height, capture.width), found)
        if note:
            warnings.warn(note, stacklevel=2)
        masks.append(mask)
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise DatasetError(f"{folder}: {len(missing)} of {len(capture)} images have no mask "
                           f"(<image stem>.png or .jpg): {shown}")
    return np.stack(masks).astype(np.float32)


def cache_folder(capture: Capture, cfg: SegmentConfig, fruit) -> Path | None:
    """Where this segmenter's masks of these images live: next to the dataset, keyed by config and images."""
    root = capture.source.path
    if not root:
        return None
    from fruitsplat.cache import code_version, digest

    parts = {"segment": plain(cfg), "names": list(capture.names)}
    if cfg.name == "color" and fruit is not None:
        parts["colour"] = plain(fruit.colour)
    if cfg.name == "grounded_sam":
        parts["prompt"] = cfg.prompt or getattr(fruit, "prompt", "")
    # the pixels themselves: an image edited, flipped or re-rendered in place gives another key
    key = digest(parts, capture.images, code_version("fruitsplat.segment"))[:10]
    return Path(root) / f"semantics_{cfg.name}_{key}"


def write_mask_folder(folder: Path, capture: Capture, masks: np.ndarray, cfg: SegmentConfig) -> None:
    """All masks into a temporary sibling folder, then one rename: a crash leaves no half-written cache."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        share_as_umask(tmp, directory=True)
        for name, mask in zip(capture.names, masks):
            target = tmp / (mask_stem(name) + ".png")
            if not target.resolve().is_relative_to(tmp.resolve()):  # names come from dataset files
                raise DatasetError(f"{name}: an image name that leads out of the mask folder {folder}; expected a "
                                   "path inside the dataset's image folder")
            write_mask(target, mask)
        write_json(tmp / "segmenter.json", {"segment": plain(cfg), "images": list(capture.names)})
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def compute_masks(segmenter, capture: Capture, progress: bool = True, desc: str = "segment") -> np.ndarray:
    out = np.zeros(capture.images.shape[:3], dtype=np.float32)
    for i in tqdm(range(len(capture)), desc=desc, unit="img", disable=not progress):
        mask = np.asarray(segmenter.segment_one(capture.image(i)), dtype=np.float32)
        if mask.shape != out.shape[1:]:
            raise RuntimeError(f"segmenter returned a {mask.shape} mask for a {out.shape[1:]} image")
        out[i] = np.clip(mask, 0, 1)
    return out


def segment_capture(capture: Capture, cfg: SegmentConfig, fruit=None, device: str = "cpu",
                    training_data: TrainingData | None = None, weights_cache: Path | None = None,
                    progress: bool = True) -> Capture:
    """The capture with masks (N, H, W) in [0, 1] from the configured segmenter."""
    if cfg.name == "gt":
        if capture.source.format != "synthetic" or capture.masks is None:
            raise ConfigError(f"segment=gt takes a synthetic scene's exact masks, but {capture.source.path} "
                              "is not a synthetic dataset with masks; use segment=files|color|unet|grounded_sam")
        return capture
    if cfg.name == "files":
        if cfg.path is None:
            if capture.masks is None:
                raise DatasetError(f"segment=files: the dataset at {capture.source.path} has no masks "
                                   "(semantics/ folder or frames' semantic_path); give segment.path=FOLDER or "
                                   "compute masks with segment=color|unet|grounded_sam")
            return capture
        folder = mask_folder(cfg.path, capture.source.path)
        return replace(capture, masks=read_mask_folder(folder, capture))
    folder = cache_folder(capture, cfg, fruit) if cfg.cache else None
    from fruitsplat.cache import entry_lock

    with contextlib.ExitStack() as held:
        if folder is not None:
            try:  # two jobs on one dataset segment it once
                held.enter_context(entry_lock(folder, "mask cache"))
            except OSError:  # a read-only dataset still segments; it just is not cached
                folder = None
        if folder is not None and (folder / "segmenter.json").is_file():
            return replace(capture, masks=read_mask_folder(folder, capture))
        return _segment(capture, cfg, fruit, device, training_data, weights_cache, progress, folder)


def _segment(capture: Capture, cfg: SegmentConfig, fruit, device: str, training_data, weights_cache, progress: bool,
             folder: Path | None) -> Capture:
    """segment_capture's computing part: masks from the segmenter, kept in `folder` when given."""
    segmenter = make_segmenter(cfg, fruit, device, training_data, weights_cache, progress)
    masks = compute_masks(segmenter, capture, progress, desc=f"segment ({cfg.name})")
    if folder is not None:
        try:
            write_mask_folder(folder, capture, masks, cfg)
        except OSError as e:  # a read-only dataset still segments; it just is not cached
            warnings.warn(f"segment: could not cache masks in {folder}: {e}", stacklevel=2)
    return replace(capture, masks=masks)


def synthetic_training_data(train, scene, cameras, render, cache_dir: str, evaluated_seed: int | None) -> TrainingData:
    """Views of other seeds of the scene preset (never the evaluated scene) as U-Net training pairs."""
    if not train.seeds:
        raise ConfigError("segment.train.seeds is empty: give synthetic seeds or segment.train.source=folder")
    if evaluated_seed is not None and evaluated_seed in train.seeds:
        raise ConfigError(f"segment.train.seeds={train.seeds} contains the evaluated scene's seed {evaluated_seed}: "
                          "the U-Net would be trained on the scene it is judged on")

    def load() -> tuple[np.ndarray, np.ndarray]:
        from fruitsplat.io import load_capture
        from fruitsplat.io.config import SyntheticDataConfig

        images, masks = [], []
        for seed in train.seeds:
            cap = load_capture(SyntheticDataConfig(cache_dir=cache_dir), replace(scene, seed=seed),
                               replace(cameras, n_views=train.n_views), render)
            images.append(cap.float_images())
            masks.append(cap.masks)
        return np.concatenate(images), np.concatenate(masks)

    from fruitsplat.cache import code_version

    key = json.dumps([plain(replace(scene, seed=0)), plain(replace(cameras, n_views=train.n_views)), plain(render),
                      code_version("fruitsplat.synth")], sort_keys=True)
    return TrainingData(key, load)


def folder_training_data(path: str | None) -> TrainingData:
    """A FruitNeRF-layout folder (images/ + semantics/) as U-Net training pairs."""
    if not path:
        raise ConfigError("segment.train.source=folder needs segment.train.path=DIR (images/ and semantics/)")

    def load() -> tuple[np.ndarray, np.ndarray]:
        from fruitsplat.io.nerfstudio import read_nerfstudio

        cap = read_nerfstudio(Path(path).expanduser())
        if cap.masks is None:
            raise DatasetError(f"segment.train.path={path}: no masks (semantics/) to train the U-Net on")
        return cap.float_images(), cap.masks

    from fruitsplat.cache import folder_fingerprint

    # the folder's files, not its name: pairs edited in place train another U-Net
    return TrainingData(folder_fingerprint(path), load)
