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
   `misidentify_points` keypoints sit on the robot's links (with high confidence); with
   probability `phantom` the tracker takes the robot itself for the person for as long: a
   whole skeleton of human proportions laid along the robot's links; with probability
   `swap` such a phantom and the worker swap identities every `swap_frames` frames;
3. latency: the frame delivered is the one captured `latency` frames earlier (none before);
4. keypoints whose confidence is below `min_confidence` are NaN: not tracked;
5. the robot self-filter (`selffilter.py`, on by default) marks missing what lies on the
   robot's links and is implausible for a human body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cep_supervisor.adapters.camera_skeleton.coco import STANDING
from cep_supervisor.service.options import option

from . import links
from .selffilter import (
    BY_BONES,
    BY_CONFIDENCE,
    BY_LOST_FRAME,
    BY_MOTION,
    DEFAULT_FILTER,
    FilterConfig,
    SelfFilter,
)

_count = np.count_nonzero

_RULES = {"confidence": BY_CONFIDENCE, "bones": BY_BONES, "motion": BY_MOTION,
          "lost frame": BY_LOST_FRAME}  # fmt: skip

# kinds of misidentification (one at a time per environment)
POINTS, PHANTOM, SWAP = 1, 2, 3


@dataclass(frozen=True)
class FaultConfig:
    """The tracker's faults (the command line's "skeleton-tracker faults": the options
    declared here)."""

    # m, per axis: uniform in [-noise, noise]
    noise: float = option(0.02, "m per axis (default 0.02)", type=float)
    # None: a frame every control tick
    camera_hz: float | None = option(None, "camera rate (default: every control tick)", type=float)
    latency: int = option(0, "frames of latency", type=int)  # frames
    drop: float = option(0.0, "probability a frame is lost", type=float)
    # probability that a keypoint's confidence is low
    low_confidence: float = option(0.0, "per keypoint probability", type=float)
    min_confidence: float = 0.5  # below it a keypoint is not tracked (NaN)
    # probability per frame that a misidentification starts
    misidentify: float = option(0.0, "per frame probability", type=float)
    misidentify_frames: tuple[int, int] = (10, 40)  # its length, uniform
    misidentify_points: int = 4  # keypoints that snap onto the robot's links
    # probability per frame that the robot is taken for the person
    phantom: float = option(0.0, "per frame probability: robot taken for a person", type=float)
    # probability per frame that worker and phantom start swapping
    swap: float = option(0.0, "per frame probability: worker/phantom swaps", type=float)
    swap_frames: tuple[int, int] = (1, 5)  # frames between two identity swaps, uniform
    phantom_scale: tuple[float, float] = (0.9, 1.1)  # the phantom's size, the worker's = 1

    def __post_init__(self):
        problems = []
        if self.noise < 0:
            problems.append(f"noise must be >= 0 (got {self.noise})")
        if self.camera_hz is not None and self.camera_hz <= 0:
            problems.append(f"camera_hz must be > 0 (got {self.camera_hz})")
        if self.latency < 0:
            problems.append(f"latency must be >= 0 frames (got {self.latency})")
        for name in ("drop", "low_confidence", "misidentify", "min_confidence", "phantom", "swap"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                problems.append(f"{name} must be a probability in [0, 1] (got {value})")
        lo, hi = self.misidentify_frames
        if not 1 <= lo <= hi:
            problems.append(f"misidentify_frames must be 1 <= low <= high (got {lo}, {hi})")
        if self.misidentify + self.phantom + self.swap > 1.0:
            problems.append("misidentify + phantom + swap must be at most 1 (one start per frame)")
        lo, hi = self.swap_frames
        if not 1 <= lo <= hi:
            problems.append(f"swap_frames must be 1 <= low <= high (got {lo}, {hi})")
        lo, hi = self.phantom_scale
        if not 0 < lo <= hi:
            problems.append(f"phantom_scale must be 0 < low <= high (got {lo}, {hi})")
        if not 1 <= self.misidentify_points <= 17:
            problems.append(f"misidentify_points must be in 1..17 (got {self.misidentify_points})")
        if problems:
            raise ValueError("; ".join(problems))


def robot_links(tcp: np.ndarray, k: int) -> np.ndarray:
    """k points (n, k, 3) spread along the robot arm from its shoulder over the elbow to the
    TCP: where a tracker that mistakes the robot for a person puts the keypoints."""
    return links.link_points(tcp, k)


def _phantom_layout() -> tuple[np.ndarray, np.ndarray]:
    """(arc, lateral), 17 each: where a phantom's keypoints lie, along the arm's axis from the
    TCP (m) and across it (m, + to the left), with the bone lengths of the worker's body
    (coco.STANDING): the hands on the gripper, the arms up the forearm, the shoulders (as wide
    as the worker's) at the elbow, the head among the elbows, the torso down the upper arm,
    the legs down the base column and on below it."""

    def bone(a, b):
        return float(np.linalg.norm(STANDING[a] - STANDING[b]))

    def rise(length, d_lateral):  # the arc between two keypoints of a bone across the arm
        return float(np.sqrt(max(length**2 - d_lateral**2, 0.0)))

    arc, lat = np.zeros(17), np.zeros(17)
    side = np.array([0, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1], dtype=float)
    lat[[9, 10]] = 0.03
    lat[[7, 8]] = 0.03
    arc[[7, 8]] = rise(bone(7, 9), 0.0)
    lat[[5, 6]] = bone(5, 6) / 2
    arc[[5, 6]] = arc[7] + rise(bone(5, 7), lat[5] - lat[7])
    lat[[11, 12]] = bone(11, 12) / 2
    arc[[11, 12]] = arc[5] + rise(bone(5, 11), lat[5] - lat[11])
    lat[[13, 14, 15, 16]] = lat[11]
    arc[[13, 14]] = arc[11] + bone(11, 13)
    arc[[15, 16]] = arc[13] + bone(13, 15)
    neck = float(STANDING[0, 2] - (STANDING[5, 2] + STANDING[6, 2]) / 2)
    arc[0] = arc[5] - neck
    lat[[1, 2]] = abs(STANDING[1, 1])
    arc[[1, 2]] = arc[0] - rise(bone(0, 1), lat[1])
    lat[[3, 4]] = abs(STANDING[3, 1])
    arc[[3, 4]] = arc[1] - rise(bone(1, 3), lat[3] - lat[1])
    return arc, lat * side


PHANTOM_ARC, PHANTOM_LATERAL = _phantom_layout()


def phantom_skeleton(tcp: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(n, 17, 3): the skeleton a tracker reports when it takes the robot at each TCP (n, 3)
    for a person of the worker's proportions times `scale` (n,): laid along the robot's links
    (links.along), so that the bone lengths alone cannot tell it from the worker."""
    scale = np.asarray(scale, dtype=np.float64).reshape(-1, 1)
    on_axis = links.along(tcp, PHANTOM_ARC[None, :] * scale)
    across = links.lateral(tcp)[:, None, :] * (PHANTOM_LATERAL[None, :] * scale)[..., None]
    return on_axis + across


class CameraSkeleton:
    """The feed for N environments (rows). `observe` returns the (k, 17, 3) keypoints the
    tracker reports for the given rows at their times `t` (s), through the robot self-filter
    unless `self_filter` is None."""

    def __init__(
        self,
        n_envs: int,
        config: FaultConfig | None = None,
        control_dt: float = 0.01,
        self_filter: FilterConfig | None = DEFAULT_FILTER,
    ):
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
        self._misid_kind = np.zeros(n_envs, dtype=np.int64)  # POINTS, PHANTOM or SWAP
        self._misid_points = np.zeros((n_envs, 17), dtype=bool)
        self._misid_slot = np.zeros((n_envs, 17), dtype=np.int64)  # which link point each takes
        self._phantom_scale = np.ones(n_envs)
        self._swap_left = np.zeros(n_envs, dtype=np.int64)  # frames until the next swap
        self._swap_phantom = np.zeros(n_envs, dtype=bool)  # the phantom has the identity now
        self._rng = np.random.default_rng()
        self._misidentifies = bool(c.misidentify or c.phantom or c.swap)
        self._noise_only = (
            c.camera_hz is None
            and c.latency == 0
            and not (c.drop or c.low_confidence or self._misidentifies)
        )
        self.self_filter = None if self_filter is None else SelfFilter(n_envs, self_filter)
        self.frames = np.zeros(n_envs, dtype=np.int64)  # frames delivered this episode
        # of the frame being delivered: each keypoint's confidence, whether the tracker put it
        # on the robot, and whether the self-filter removed it (NaN / False before the first)
        self.confidence = np.full((n_envs, 17), np.nan)
        self.misidentified = np.zeros((n_envs, 17), dtype=bool)
        self.filtered = np.zeros((n_envs, 17), dtype=bool)
        self._filtered_any = False
        # what the self-filter did with the keypoints the tracker found, over the feed's life:
        # `misplaced` are those it put on the robot; `caught_by` the rules that flagged the
        # misplaced ones it removed (a keypoint may be flagged by several)
        self.filter_stats = {
            "keypoints": 0, "misplaced": 0, "misplaced_removed": 0, "worker_removed": 0,
            "caught_by": dict.fromkeys(_RULES, 0),
        }  # fmt: skip

    def reset(self, rows, rng: np.random.Generator) -> None:
        rows = np.atleast_1d(rows)
        self._rng = rng
        self._frames[rows] = np.nan
        self._captured[rows] = 0
        self._frame_index[rows] = -1
        self._out[rows] = np.nan
        self._misid_left[rows] = 0
        self._misid_kind[rows] = 0
        self._misid_points[rows] = False
        self._swap_left[rows] = 0
        self._swap_phantom[rows] = False
        self.frames[rows] = 0
        self.confidence[rows] = np.nan
        self.misidentified[rows] = False
        self.filtered[rows] = False
        if self.self_filter is not None:
            self.self_filter.reset(rows)

    # ---------------------------------------------------------------------------------- tick
    def observe(
        self, truth: np.ndarray, rows: np.ndarray, t: np.ndarray, tcp: np.ndarray
    ) -> np.ndarray:
        """truth (k, 17, 3), or (k, 17, 4) with the tracker's own confidence; rows, t (k,);
        tcp (k, 3) for where the robot's links are."""
        c = self.config
        rows = np.asarray(rows)
        t = np.asarray(t, dtype=np.float64)
        if self._noise_only and truth.shape[-1] == 3:
            return self._noisy(truth, rows, t, tcp)
        if c.camera_hz is None:
            index = np.rint(t / self.control_dt).astype(np.int64)
        else:
            index = np.floor(t * c.camera_hz + 1e-9).astype(np.int64)
        due = index != self._frame_index[rows]
        if _count(due):
            self._capture(rows[due], truth[due], tcp[due], t[due])
            self._frame_index[rows[due]] = index[due]
        return self._out[rows].copy()

    def _noisy(self, truth, rows, t, tcp) -> np.ndarray:
        """The common case (a frame every tick, no latency, nothing lost or misplaced): the
        truth plus noise, without the frame ring; the same draws as the general path."""
        noise = self.config.noise
        out = truth + self._rng.uniform(-noise, noise, truth.shape) if noise else truth.copy()
        self.confidence[rows] = 1.0
        out = self._filter(rows, out, self.confidence[rows], t, tcp)
        self._out[rows] = out
        self.frames[rows] += 1
        return out

    def _filter(self, rows, out, confidence, t, tcp, misplaced=None) -> np.ndarray:
        f = self.self_filter
        if f is None:
            return out
        seen_before = f.counters["keypoints"]
        out_before = out
        out = f.apply(rows, out, confidence, t, tcp)
        stats = self.filter_stats
        stats["keypoints"] += f.counters["keypoints"] - seen_before
        if not f.any_removed and (misplaced is None or not misplaced.any()):
            if self._filtered_any:
                self.filtered[rows] = False
                self._filtered_any = not isinstance(rows, slice) and len(rows) < self.n
            return out
        removed = f.removed[rows]
        self.filtered[rows] = removed
        self._filtered_any = True
        seen = np.isfinite(out_before).all(axis=-1)
        misplaced = np.zeros_like(seen) if misplaced is None else misplaced & seen
        caught = misplaced & removed
        stats["misplaced"] += int(misplaced.sum())
        stats["misplaced_removed"] += int(caught.sum())
        stats["worker_removed"] += int((removed & seen & ~misplaced).sum())
        flags = f.flags[rows]
        for name, bit in _RULES.items():
            stats["caught_by"][name] += int((caught & (flags & bit > 0)).sum())
        return out

    def _capture(self, rows, truth, tcp, t) -> None:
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
        if self._misidentifies:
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
            out[ready] = self._filter(
                rows[ready],
                np.where(tracked[..., None], old[..., :3], np.nan),
                old[..., 3],
                t[ready],
                tcp[ready],
                old[..., 4] > 0,
            )
            confidence[ready] = old[..., 3]
            misidentified[ready] = old[..., 4] > 0
        self._out[rows] = out
        self.confidence[rows] = confidence
        self.misidentified[rows] = misidentified
        self.frames[rows] += ready

    def _misidentify(self, rows: np.ndarray, frame: np.ndarray, tcp: np.ndarray) -> None:
        """Start misidentifications (one at a time per row) and put the active ones into the
        frame: keypoints on the links (POINTS), a phantom on the robot (PHANTOM), or the
        phantom and the worker swapping identities (SWAP)."""
        c = self.config
        rng = self._rng
        left = self._misid_left[rows]
        draw = rng.random(len(rows))
        idle = left == 0
        kind = np.where(
            draw < c.misidentify,
            POINTS,
            np.where(draw < c.misidentify + c.phantom, PHANTOM,
                     np.where(draw < c.misidentify + c.phantom + c.swap, SWAP, 0)),
        )  # fmt: skip
        start = idle & (kind > 0)
        if _count(start):
            lo, hi = c.misidentify_frames
            new = rows[start]
            self._misid_left[new] = rng.integers(lo, hi + 1, size=len(new))
            self._misid_kind[new] = kind[start]
            pts = new[kind[start] == POINTS]
            if len(pts):
                pick = np.argsort(rng.random((len(pts), 17)), axis=1)[:, : c.misidentify_points]
                points = np.zeros((len(pts), 17), dtype=bool)
                np.put_along_axis(points, pick, True, axis=1)
                self._misid_points[pts] = points
                self._misid_slot[pts] = rng.integers(0, 8, size=(len(pts), 17))
            body = new[kind[start] != POINTS]
            if len(body):
                self._phantom_scale[body] = rng.uniform(*c.phantom_scale, size=len(body))
                self._swap_phantom[body] = True  # a swap begins with the phantom
            swaps = new[kind[start] == SWAP]
            if len(swaps):
                self._swap_left[swaps] = rng.integers(
                    c.swap_frames[0], c.swap_frames[1] + 1, size=len(swaps)
                )
        active = self._misid_left[rows] > 0
        if not _count(active):
            return
        kinds = self._misid_kind[rows]
        on_points = np.flatnonzero(active & (kinds == POINTS))
        if len(on_points):
            links8 = robot_links(tcp[on_points], 8)  # (a, 8, 3)
            slots = self._misid_slot[rows[on_points]]
            on_robot = np.take_along_axis(links8, slots[..., None], axis=1)  # (a, 17, 3)
            if c.noise:
                on_robot = on_robot + rng.uniform(-c.noise, c.noise, on_robot.shape)
            self._put(frame, on_points, self._misid_points[rows[on_points]], on_robot)
        as_phantom = np.flatnonzero(active & (kinds != POINTS) & self._swap_phantom[rows])
        if len(as_phantom):
            body = phantom_skeleton(tcp[as_phantom], self._phantom_scale[rows[as_phantom]])
            if c.noise:
                body = body + rng.uniform(-c.noise, c.noise, body.shape)
            self._put(frame, as_phantom, np.ones((len(as_phantom), 17), dtype=bool), body)
        swapping = rows[active & (kinds == SWAP)]
        if len(swapping):
            self._swap_left[swapping] -= 1
            flip = swapping[self._swap_left[swapping] <= 0]
            if len(flip):
                self._swap_phantom[flip] = ~self._swap_phantom[flip]
                self._swap_left[flip] = rng.integers(
                    c.swap_frames[0], c.swap_frames[1] + 1, size=len(flip)
                )
        self._misid_left[rows[active]] -= 1

    @staticmethod
    def _put(frame: np.ndarray, idx: np.ndarray, which: np.ndarray, where: np.ndarray) -> None:
        """Put the keypoints `which` (a, 17) of frame rows `idx` at `where` (a, 17, 3), with
        the high confidence of a tracker sure of its mistake."""
        sub = frame[idx]
        sub[..., :3] = np.where(which[..., None], where, sub[..., :3])
        sub[..., 3] = np.where(which, 0.9, sub[..., 3])
        sub[..., 4] = which
        frame[idx] = sub
