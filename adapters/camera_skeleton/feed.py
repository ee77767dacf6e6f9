"""What a skeleton tracker delivers: ground-truth (or recorded) COCO-17 keypoints turned into
noisy, late, sometimes missing and sometimes wrong frames, for a batch of environments.

The paper's tracker is an overhead camera with YOLOv7 pose estimation; training adds up to
0.02 m of noise per keypoint and axis, and on the real robot the tracker sometimes took the
robot's joints for the person's. Each fault is seeded (through `reset(rows, rng)`) and
configurable (`FaultConfig`); with every fault off, the feed returns its input unchanged.

A control tick (`observe`) goes:
1. camera: a frame is captured only when the camera's clock (`camera_hz`) ticks; between
   frames the last delivered frame is held;
2. capture: the keypoints plus uniform noise in [-noise, +noise] per axis, a confidence per
   keypoint (`low_confidence` of them below `min_confidence`), the whole frame lost with
   probability `drop` (the tracker found nobody), and misidentification: with probability
   `misidentify` per frame an episode of `misidentify_frames` frames starts in which
   `misidentify_points` keypoints sit on the robot's links (with high confidence);
3. latency: the frame delivered is the one captured `latency` frames earlier (none before);
4. keypoints whose confidence is below `min_confidence` are NaN: not tracked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cep_supervisor.engine.kernels import count_nonzero as _count

ROBOT_SHOULDER = np.array([0.0, 0.0, 0.36])  # an LBR iiwa's second joint, robot frame (m)
ELBOW_LIFT = 0.25  # m: the elbow above the middle of shoulder and TCP


@dataclass(frozen=True)
class FaultConfig:
    noise: float = 0.02  # m, per axis: uniform in [-noise, noise]
    camera_hz: float | None = None  # None: a frame every control tick
    latency: int = 0  # frames
    drop: float = 0.0  # probability that a frame is lost
    low_confidence: float = 0.0  # probability that a keypoint's confidence is low
    min_confidence: float = 0.5  # below it a keypoint is not tracked (NaN)
    misidentify: float = 0.0  # probability per frame that a misidentification starts
    misidentify_frames: tuple[int, int] = (10, 40)  # its length, uniform
    misidentify_points: int = 4  # keypoints that snap onto the robot's links

    def __post_init__(self):
        problems = []
        if self.noise < 0:
            problems.append(f"noise must be >= 0 (got {self.noise})")
        if self.camera_hz is not None and self.camera_hz <= 0:
            problems.append(f"camera_hz must be > 0 (got {self.camera_hz})")
        if self.latency < 0:
            problems.append(f"latency must be >= 0 frames (got {self.latency})")
        for name in ("drop", "low_confidence", "misidentify", "min_confidence"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                problems.append(f"{name} must be a probability in [0, 1] (got {value})")
        lo, hi = self.misidentify_frames
        if not 1 <= lo <= hi:
            problems.append(f"misidentify_frames must be 1 <= low <= high (got {lo}, {hi})")
        if not 1 <= self.misidentify_points <= 17:
            problems.append(f"misidentify_points must be in 1..17 (got {self.misidentify_points})")
        if problems:
            raise ValueError("; ".join(problems))


def robot_links(tcp: np.ndarray, k: int) -> np.ndarray:
    """k points (n, k, 3) spread along the robot arm from its shoulder over the elbow to the
    TCP: where a tracker that mistakes the robot for a person puts the keypoints."""
    shoulder = np.broadcast_to(ROBOT_SHOULDER, tcp.shape)
    elbow = (shoulder + tcp) / 2 + np.array([0.0, 0.0, ELBOW_LIFT])
    s = (np.arange(k) + 1.0) / k * 2.0  # 0..2: shoulder-elbow, then elbow-TCP
    first = s <= 1.0
    a = np.where(first, s, s - 1.0)[None, :, None]
    start = np.where(first[None, :, None], shoulder[:, None, :], elbow[:, None, :])
    end = np.where(first[None, :, None], elbow[:, None, :], tcp[:, None, :])
    return start + a * (end - start)


class CameraSkeleton:
    """The feed for N environments (rows). `observe` returns the (k, 17, 3) keypoints the
    tracker reports for the given rows at their times `t` (s)."""

    def __init__(self, n_envs: int, config: FaultConfig | None = None, control_dt: float = 0.01):
        self.config = config or FaultConfig()
        self.n = n_envs
        self.control_dt = control_dt
        c = self.config
        depth = c.latency + 1
        # the last latency + 1 captured frames: x, y, z, confidence, misidentified (0/1)
        self._frames = np.full((n_envs, depth, 17, 5), np.nan)
        self._captured = np.zeros(n_envs, dtype=np.int64)  # frames captured this episode
        self._frame_index = np.full(n_envs, -1, dtype=np.int64)  # camera clock at the last frame
        self._out = np.full((n_envs, 17, 3), np.nan)  # what is delivered until the next frame
        self._misid_left = np.zeros(n_envs, dtype=np.int64)  # frames of misidentification left
        self._misid_points = np.zeros((n_envs, 17), dtype=bool)
        self._misid_slot = np.zeros((n_envs, 17), dtype=np.int64)  # which link point each takes
        self._rng = np.random.default_rng()
        self._noise_only = (
            c.camera_hz is None
            and c.latency == 0
            and not (c.drop or c.low_confidence or c.misidentify)
        )
        self.frames = np.zeros(n_envs, dtype=np.int64)  # frames delivered this episode
        # of the frame being delivered: each keypoint's confidence, and whether the tracker
        # put it on the robot (NaN / False before the first frame)
        self.confidence = np.full((n_envs, 17), np.nan)
        self.misidentified = np.zeros((n_envs, 17), dtype=bool)

    def reset(self, rows, rng: np.random.Generator) -> None:
        rows = np.atleast_1d(rows)
        self._rng = rng
        self._frames[rows] = np.nan
        self._captured[rows] = 0
        self._frame_index[rows] = -1
        self._out[rows] = np.nan
        self._misid_left[rows] = 0
        self._misid_points[rows] = False
        self.frames[rows] = 0
        self.confidence[rows] = np.nan
        self.misidentified[rows] = False

    # ---------------------------------------------------------------------------------- tick
    def observe(
        self, truth: np.ndarray, rows: np.ndarray, t: np.ndarray, tcp: np.ndarray
    ) -> np.ndarray:
        """truth (k, 17, 3), or (k, 17, 4) with the tracker's own confidence; rows, t (k,);
        tcp (k, 3) for where the robot's links are."""
        c = self.config
        rows = np.asarray(rows)
        if self._noise_only and truth.shape[-1] == 3:
            return self._noisy(truth, rows)
        if c.camera_hz is None:
            index = np.rint(np.asarray(t) / self.control_dt).astype(np.int64)
        else:
            index = np.floor(np.asarray(t) * c.camera_hz + 1e-9).astype(np.int64)
        due = index != self._frame_index[rows]
        if _count(due):
            self._capture(rows[due], truth[due], tcp[due])
            self._frame_index[rows[due]] = index[due]
        return self._out[rows].copy()

    def _noisy(self, truth: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """The common case (a frame every tick, no latency, nothing lost or misplaced): the
        truth plus noise, without the frame ring; the same draws as the general path."""
        noise = self.config.noise
        out = truth + self._rng.uniform(-noise, noise, truth.shape) if noise else truth.copy()
        self._out[rows] = out
        self.confidence[rows] = 1.0
        self.frames[rows] += 1
        return out

    def _capture(self, rows: np.ndarray, truth: np.ndarray, tcp: np.ndarray) -> None:
        c = self.config
        rng = self._rng
        k = len(rows)
        frame = np.zeros((k, 17, 5))
        frame[..., :3] = truth[..., :3]
        if truth.shape[-1] == 4:
            frame[..., 3] = truth[..., 3]
        else:
            frame[..., 3] = 1.0
        if c.noise:
            frame[..., :3] += rng.uniform(-c.noise, c.noise, (k, 17, 3))
        if c.low_confidence:
            low = rng.random((k, 17)) < c.low_confidence
            frame[..., 3] = np.where(
                low, rng.uniform(0.0, c.min_confidence, (k, 17)), frame[..., 3]
            )
        if c.misidentify:
            self._misidentify(rows, frame, tcp)
        if c.drop:
            frame[rng.random(k) < c.drop, :, 3] = 0.0
        # latency: a ring of the last latency + 1 frames per row
        depth = c.latency + 1
        slot = self._captured[rows] % depth
        self._frames[rows, slot] = frame
        self._captured[rows] += 1
        ready = self._captured[rows] > c.latency
        out = np.full((k, 17, 3), np.nan)
        confidence = np.full((k, 17), np.nan)
        misidentified = np.zeros((k, 17), dtype=bool)
        if _count(ready):
            old = self._frames[rows[ready], (self._captured[rows[ready]] - 1 - c.latency) % depth]
            tracked = old[..., 3] >= c.min_confidence
            out[ready] = np.where(tracked[..., None], old[..., :3], np.nan)
            confidence[ready] = old[..., 3]
            misidentified[ready] = old[..., 4] > 0
        self._out[rows] = out
        self.confidence[rows] = confidence
        self.misidentified[rows] = misidentified
        self.frames[rows] += ready

    def _misidentify(self, rows: np.ndarray, frame: np.ndarray, tcp: np.ndarray) -> None:
        c = self.config
        rng = self._rng
        left = self._misid_left[rows]
        start = (left == 0) & (rng.random(len(rows)) < c.misidentify)
        if _count(start):
            lo, hi = c.misidentify_frames
            new = rows[start]
            self._misid_left[new] = rng.integers(lo, hi + 1, size=len(new))
            pick = np.argsort(rng.random((len(new), 17)), axis=1)[:, : c.misidentify_points]
            points = np.zeros((len(new), 17), dtype=bool)
            np.put_along_axis(points, pick, True, axis=1)
            self._misid_points[new] = points
            self._misid_slot[new] = rng.integers(0, 8, size=(len(new), 17))
        active = self._misid_left[rows] > 0
        if not _count(active):
            return
        idx = np.flatnonzero(active)
        links = robot_links(tcp[idx], 8)  # (a, 8, 3)
        slots = self._misid_slot[rows[idx]]
        on_robot = np.take_along_axis(links, slots[..., None], axis=1)  # (a, 17, 3)
        if c.noise:
            on_robot = on_robot + rng.uniform(-c.noise, c.noise, on_robot.shape)
        which = self._misid_points[rows[idx]]
        sub = frame[idx]
        sub[..., :3] = np.where(which[..., None], on_robot, sub[..., :3])
        sub[..., 3] = np.where(which, 0.9, sub[..., 3])  # the tracker is sure of them
        sub[..., 4] = which
        frame[idx] = sub
        self._misid_left[rows[idx]] -= 1
