"""Images (N, H, W, 3) -> fruit masks (N, H, W) with Grounding DINO boxes from a text prompt and SAM masks.

An adapter over the `transformers` implementations (the `sam` extra), loaded from local folders only:
nothing is downloaded at run time. Per image: boxes whose score passes `box_threshold` for the prompt
(a singular noun, the paper found it better than plural), one SAM mask per box, the paper's optional
"drop masks larger than 20% of the image" filter, and the union of what is left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fruitsplat.errors import ConfigError
from fruitsplat.segment.config import GroundedSamSegmentConfig


def _require(path: str, key: str, what: str) -> Path:
    if not path:
        raise ConfigError(f"segment.{key} is empty: give the local folder of a {what} checkpoint in the transformers "
                          f"format (e.g. `huggingface-cli download` it once, then segment.{key}=/path/to/folder)")
    p = Path(path).expanduser()
    if not (p / "config.json").is_file():
        raise ConfigError(f"segment.{key}={p}: no {what} checkpoint there (expected config.json and weights from "
                          f"save_pretrained / a Hugging Face snapshot; download it once and put it in that folder)")
    return p


def _transformers():
    try:
        import transformers
    except ImportError as e:
        raise ConfigError("segment=grounded_sam needs the optional `transformers` package: "
                          "pip install 'fruitsplat[sam]'") from e
    return transformers


class GroundedSamSegmenter:
    def __init__(self, cfg: GroundedSamSegmentConfig, prompt: str, device: str = "cpu"):
        import torch

        tf = _transformers()
        text = (cfg.prompt or prompt or "").strip()
        if not text:
            raise ConfigError("segment.prompt and fruit.prompt are both empty: give the fruit's name, e.g. 'apple'")
        self.cfg, self.device = cfg, torch.device(device)
        # Grounding DINO separates phrases with '.', and expects lower case
        self.text = text.lower() if text.endswith(".") else text.lower() + "."
        dino_dir, sam_dir = _require(cfg.dino, "dino", "Grounding DINO"), _require(cfg.sam, "sam", "SAM")
        self.dino_processor = tf.AutoProcessor.from_pretrained(dino_dir)
        self.dino = tf.GroundingDinoForObjectDetection.from_pretrained(dino_dir).to(self.device).eval()
        self.sam_processor = tf.SamProcessor.from_pretrained(sam_dir)
        self.sam = tf.SamModel.from_pretrained(sam_dir).to(self.device).eval()

    def boxes(self, image_u8: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (B, 4) boxes x0, y0, x1, y1 in pixels, best first, at most max_boxes."""
        import torch

        h, w = image_u8.shape[:2]
        inputs = self.dino_processor(images=image_u8, text=self.text, return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.dino(**inputs)
        det = self.dino_processor.post_process_grounded_object_detection(
            out, inputs["input_ids"], threshold=self.cfg.box_threshold, text_threshold=self.cfg.text_threshold,
            target_sizes=[(h, w)])[0]
        order = torch.argsort(det["scores"], descending=True)[: self.cfg.max_boxes]
        boxes = det["boxes"][order].cpu().numpy().astype(np.float64)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        return boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]

    def segment_one(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) float in [0, 1] -> (H, W) float32 in {0, 1}."""
        import torch

        h, w = image.shape[:2]
        image_u8 = np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)
        boxes = self.boxes(image_u8)
        mask = np.zeros((h, w), dtype=bool)
        if len(boxes) == 0:
            return mask.astype(np.float32)
        inputs = self.sam_processor(images=image_u8, input_boxes=[boxes.tolist()], return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.sam(**inputs, multimask_output=False)
        masks = self.sam_processor.image_processor.post_process_masks(
            out.pred_masks.cpu(), inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu())[0]
        masks = masks[:, 0].numpy().astype(bool)  # (B, H, W)
        if self.cfg.drop_large:
            masks = masks[masks.reshape(len(masks), -1).mean(1) <= self.cfg.max_area_fraction]
        if len(masks):
            mask = masks.any(0)
        return mask.astype(np.float32)
