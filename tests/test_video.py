"""Video input: frames picked a step of motion apart, the sharpest of each step, reused while the video is the same."""

import json

import cv2
import numpy as np
import pytest

from fruitsplat.errors import DatasetError
from fruitsplat.io.video import FRAMES_RECORD, VideoOptions, extract_frames

WIDTH, HEIGHT, STEP = 320, 240, 2  # pixels; the camera pans STEP pixels a frame


def _pan_video(path, frames=150, still_at=60, still=30, blur_every=3):
    """A pan across a textured scene, STEP px a frame, standing still for `still` frames at `still_at`; every
    `blur_every`-th frame motion-blurred. Returns each frame's x offset."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (HEIGHT, 2 * WIDTH + frames * STEP, 3), dtype=np.uint8), (0, 0), 2)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (WIDTH, HEIGHT))
    offsets, x = [], 0
    for i in range(frames + still):
        if not (still_at <= i < still_at + still):
            x += STEP
        frame = texture[:, x:x + WIDTH].copy()
        if i % blur_every == 1:
            frame = cv2.blur(frame, (15, 1))
        writer.write(frame)
        offsets.append(x)
    writer.release()
    return np.array(offsets), blur_every


def test_a_video_gives_its_sharp_frames_a_step_of_motion_apart_and_none_while_standing_still(tmp_path):
    video = tmp_path / "walk.mp4"
    offsets, blur_every = _pan_video(video)
    opts = VideoOptions(spacing=0.04)
    out = extract_frames(video, opts, progress=False)
    kept = json.loads((out / FRAMES_RECORD).read_text())["frames"]
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"frame_{i:06d}.jpg" for i in kept]
    gaps = np.diff(offsets[kept])
    step_px = opts.spacing * WIDTH
    assert abs(np.median(gaps) - step_px) < 0.35 * step_px, gaps  # evenly spaced by the motion, not by time
    assert np.all(gaps > 0)  # never two frames from where the walker stood still
    assert all(i % blur_every != 1 for i in kept[1:]), kept  # a sharper neighbour always beats a blurred frame
    assert 0.7 * offsets[-1] / step_px <= len(kept) <= 1.3 * offsets[-1] / step_px + 1


def test_the_frames_are_reused_for_the_same_video_and_picked_again_for_other_settings(tmp_path):
    video = tmp_path / "walk.mp4"
    _pan_video(video, frames=40, still=0)
    out = extract_frames(video, VideoOptions(), progress=False)
    stamp = (out / FRAMES_RECORD).stat().st_mtime_ns
    first = json.loads((out / FRAMES_RECORD).read_text())["frames"]
    assert extract_frames(video, VideoOptions(), progress=False) == out
    assert (out / FRAMES_RECORD).stat().st_mtime_ns == stamp  # reused, not picked again
    fewer = extract_frames(video, VideoOptions(spacing=0.12), progress=False)
    record = json.loads((fewer / FRAMES_RECORD).read_text())
    assert record["source"]["options"]["spacing"] == 0.12 and len(record["frames"]) < len(first)
    assert len(list((fewer / "images").iterdir())) == len(record["frames"])  # no frame of the first pick is left


def test_a_file_that_is_no_video_is_one_line(tmp_path):
    bad = tmp_path / "walk.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(DatasetError, match="walk.mp4"):
        extract_frames(bad, progress=False)
    assert not (tmp_path / "walk.mp4.frames").exists()  # nothing half-written left behind
