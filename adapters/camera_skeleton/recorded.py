"""Recorded keypoints: JSON Lines with one frame per line, the shape a 3-D pose pipeline
produces.

A line is either the frame itself, 17 entries `[x, y, z, confidence]` in COCO-17 order
(robot frame, metres; `null` for a keypoint not found), or an object with the frame under
`"keypoints"` and optionally `"t"` (seconds). Frames without `"t"` are `1 / fps` apart.

    [[0.55, 0.21, 0.12, 0.97], [0.54, 0.23, 0.15, 0.95], ...]
    {"t": 0.033, "keypoints": [[0.55, 0.21, 0.12, 0.97], ...]}
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .feed import CameraSkeleton, FaultConfig


class RecordingError(ValueError):
    """A recorded keypoint file that is not in the documented format: says where."""


def _frame(value, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 17:
        raise RecordingError(f"{where}: a frame is a list of 17 keypoints")
    out = np.full((17, 4), np.nan)
    for i, kp in enumerate(value):
        if kp is None:
            continue
        if not isinstance(kp, list) or len(kp) != 4:
            raise RecordingError(f"{where}: keypoint {i} must be [x, y, z, confidence] or null")
        try:
            out[i] = [np.nan if v is None else float(v) for v in kp]
        except (TypeError, ValueError):
            raise RecordingError(f"{where}: keypoint {i} is not all numbers") from None
    return out


def read_keypoints(path: str | Path, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """(times (F,), frames (F, 17, 4)) of a recorded keypoint file."""
    times, frames = [], []
    with open(path, encoding="utf-8") as fh:
        for number, line in enumerate(fh, start=1):
            line = line.strip()
            if not line:
                continue
            where = f"{path}:{number}"
            try:
                value = json.loads(line)
            except json.JSONDecodeError as exc:
                raise RecordingError(f"{where}: not JSON ({exc.msg})") from None
            t = None
            if isinstance(value, dict):
                if "keypoints" not in value:
                    raise RecordingError(f"{where}: an object needs a 'keypoints' field")
                t = value.get("t")
                if t is not None and not isinstance(t, int | float):
                    raise RecordingError(f"{where}: field 't' must be a number of seconds")
                value = value["keypoints"]
            frames.append(_frame(value, where))
            times.append(len(times) / fps if t is None else float(t))
    if not frames:
        raise RecordingError(f"{path}: no frames")
    times = np.array(times)
    if np.any(np.diff(times) <= 0):
        raise RecordingError(f"{path}: frame times must increase")
    return times, np.array(frames)


def write_keypoints(path: str | Path, times: np.ndarray, frames: np.ndarray) -> None:
    """Write frames (F, 17, 4) in the documented format (NaN as null)."""
    with open(path, "w", encoding="utf-8") as fh:
        for t, frame in zip(times, frames, strict=True):
            rows = [[None if v != v else round(float(v), 6) for v in kp] for kp in frame]
            fh.write(json.dumps({"t": round(float(t), 6), "keypoints": rows}) + "\n")


class RecordedSource:
    """The recorded frame at a time: the last frame at or before t, looping over the file."""

    def __init__(self, path: str | Path, fps: float = 30.0):
        self.times, self.frames = read_keypoints(path, fps)
        step = np.median(np.diff(self.times)) if len(self.times) > 1 else 1.0 / fps
        self.period = self.times[-1] - self.times[0] + step

    def at(self, t: np.ndarray) -> np.ndarray:
        """(k, 17, 4) frames for the times t (k,), in seconds from the recording's start."""
        local = (np.asarray(t, dtype=np.float64) % self.period) + self.times[0]
        idx = np.searchsorted(self.times, local + 1e-9, side="right") - 1
        return self.frames[np.clip(idx, 0, len(self.frames) - 1)]


class RecordedFeed(CameraSkeleton):
    """A `SkeletonFeed` that shows the camera a recording instead of the simulated worker:
    the frame of the recording at each row's time, through the faults (by default none but
    the recording's own confidences)."""

    def __init__(
        self, n_envs: int, source: RecordedSource, config: FaultConfig | None = None, **kw
    ):
        super().__init__(n_envs, config or FaultConfig(noise=0.0), **kw)
        self.source = source

    def observe(self, truth, rows, t, tcp):
        return super().observe(self.source.at(t), rows, t, tcp)
