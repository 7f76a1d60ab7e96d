"""A video of a walk (data.path=walk.mp4) -> a folder of its sharp frames a step of motion apart, for SfM.

A video holds 30 frames a second, nearly all of them views SfM does not need, and some blurred by the walk. The
picker measures the motion between consecutive frames (median optical flow at a small size, as a share of the image
width) and keeps one frame each `spacing` of motion: the sharpest (variance of the Laplacian) of the frames in the
second half of that step. Steady walking gives evenly spaced frames; standing still gives none; a fast pan gives
more. The frames go to `<video>.frames/images/`, written in a staging folder and renamed into place, with a record of
the video and the settings, so a rerun with the same video reuses them and a changed one is extracted again.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from fruitsplat.domains import fraction_above_zero, knob, open_fraction
from fruitsplat.errors import DatasetError

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
FLOW_WIDTH = 160  # pixels: the motion is measured at this width (the median flow needs no detail)
FRAMES_RECORD = "frames.json"
JPEG_QUALITY = 95


@dataclass
class VideoOptions:
    """Mirrors `data.video`: how frames are picked from a video."""

    # the view moves this share of the image width between kept frames
    spacing: float = knob(0.04, open_fraction("a share of the image width in (0, 1)"))
    # the sharpest frame of the last share of each step is kept
    candidates: float = knob(0.5, fraction_above_zero("a fraction in (0, 1]"))


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES and path.is_file()


def frames_folder(video: Path) -> Path:
    return video.with_name(video.name + ".frames")


def _fingerprint(video: Path, opts: VideoOptions) -> dict:
    st = video.stat()
    return {"video": video.name, "bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "options": asdict(opts)}


def _small_gray(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    return cv2.cvtColor(cv2.resize(frame, (FLOW_WIDTH, max(1, round(h * FLOW_WIDTH / w))),
                                   interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: high for a crisp frame, low for a blurred one."""
    return float(cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var())


def motion(prev_gray: np.ndarray, gray: np.ndarray) -> float:
    """Median optical-flow length between two small grey frames, as a share of their width."""
    flow = cv2.calcOpticalFlowFarneback(prev_gray, gray, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    return float(np.median(np.linalg.norm(flow, axis=-1)) / gray.shape[1])


def pick_frames(video: Path, opts: VideoOptions, write, progress: bool = True) -> list[int]:
    """Walk the video once; `write(index, frame)` each kept frame. Returns the kept frame indices."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise DatasetError(f"data.path={video}: OpenCV cannot open it as a video")
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    kept: list[int] = []
    window: list[tuple[float, int, np.ndarray]] = []  # (sharpness, index, frame) in this step's second half
    moved, prev, index = 0.0, None, -1
    with tqdm(total=total, desc="video frames", unit="frame", disable=not progress) as bar:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            index += 1
            bar.update(1)
            gray = _small_gray(frame)
            if prev is None:  # the first frame starts the walk
                kept.append(index)
                write(index, frame)
                prev = gray
                continue
            moved += motion(prev, gray)
            prev = gray
            if moved >= (1 - opts.candidates) * opts.spacing:
                window.append((sharpness(frame), index, frame))
            if moved >= opts.spacing and window:
                _, best, best_frame = max(window, key=lambda w: w[0])
                kept.append(best)
                write(best, best_frame)
                after = [w for w in window if w[1] > best]
                # the motion since the kept frame carries into the next step
                moved = moved * len(after) / max(1, len(window))
                window = []
    cap.release()
    if index < 0:
        raise DatasetError(f"data.path={video}: the video has no frames OpenCV can read")
    return kept


def extract_frames(video: str | Path, opts: VideoOptions | None = None, progress: bool = True) -> Path:
    """The frames folder of `video` (with images/), extracted on first use and reused while the video and the
    options are the same."""
    video = Path(video).expanduser()
    opts = opts or VideoOptions()
    out = frames_folder(video)
    wanted = _fingerprint(video, opts)
    record = out / FRAMES_RECORD
    if record.is_file():
        try:
            if json.loads(record.read_text()).get("source") == wanted:
                return out
        except ValueError:
            pass
    if out.exists() and not record.is_file():
        raise DatasetError(f"{out}: exists and is not a folder of frames fruitsplat picked from {video.name}; move it "
                           "away")
    staging = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "images").mkdir(parents=True)
    names = []

    def write(i: int, frame: np.ndarray) -> None:
        name = f"frame_{i:06d}.jpg"
        if not cv2.imwrite(str(staging / "images" / name), frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"{staging / 'images' / name}: could not write the frame")
        names.append(name)

    try:
        kept = pick_frames(video, opts, write, progress)
        (staging / FRAMES_RECORD).write_text(json.dumps({"source": wanted, "frames": kept}, indent=1) + "\n")
        if out.exists():  # our frames of another video or other options; SfM's model of them goes with them
            shutil.rmtree(out)
        os.replace(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(f"video: kept {len(kept)} frames of {video.name} -> {out / 'images'}")
    return out
