"""The robot self-filter: keypoints that the tracker put on the robot's own links are marked
missing, and a real worker whose hand is on the robot is passed on (docs/skeleton.md).

A keypoint is removed when it is *on the robot* (within `margin` of a link's capsule,
`links.py`) *and implausible for a human body*, by any of the rules that are on:
- **confidence**: its confidence is below `min_confidence` (a keypoint on the robot needs more
  than the tracker's own threshold);
- **bones**: a bone (the COCO-17 chain) to a keypoint that moved plausibly is not of the length
  of this skeleton's own recent estimate (within `bone_tolerance`, plus the position error);
- **motion**: it is further from where it was last passed on than a body part moves in the
  time since (`max_speed`, for at most `track_horizon`, plus the position error), or it was
  never passed on: a keypoint is believed on the robot once it was followed there.
And **lost frames**: a frame whose tracked keypoints are mostly (`lost_fraction`) on the robot
and implausible is lost as a whole, as if the tracker had found nobody.

Keypoints off the robot are never removed (the filter can only hide what is on the robot),
and they always move the keypoint's track on, so the worker is found again wherever it walked
while not seen. Hiding is bounded: a keypoint flagged by the motion rule alone that stays on a
plausible path of its own, with its bones to the keypoints around it of the right length (or
not known yet), is taken back after `reacquire` seconds. The bone-length estimate is a running
mean over the bones passed on, per environment and bone. Everything is vectorised over the
environments of the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from cep_supervisor.adapters.camera_skeleton.coco import BONES

from . import links

_A = np.array([a for a, _ in BONES])
_B = np.array([b for _, b in BONES])
# (bones, 17): one-hot of each bone's first and second end
_END_A = np.eye(17)[_A]
_END_B = np.eye(17)[_B]
_BONE_EVERY = 4  # frames with nothing on the robot per bone sample


@dataclass(frozen=True)
class FilterConfig:
    """Each rule is on by default; see the module's docstring and docs/skeleton.md."""

    margin: float = 0.10  # m from a link's surface: a keypoint this close is on the robot
    position_error: float = 0.035  # m: a tracked keypoint's error (0.02 m per axis: 0.035)
    confidence: bool = True
    min_confidence: float = 0.8  # below it, a keypoint on the robot is implausible
    bones: bool = True
    bone_tolerance: float = 0.2  # of the bone's estimated length (plus 2 x position_error)
    bone_warmup: int = 5  # frames of a bone before its estimate is used
    bone_memory: int = 50  # frames: the running mean forgets over about this many
    motion: bool = True
    max_speed: float = 2.0  # m/s: a hand's approach speed (ISO 13855)
    track_horizon: float = 0.1  # s: the motion allowed grows with the time unseen up to this
    reacquire: float = 0.5  # s: a keypoint that fits the body this long is taken back
    lost_frames: bool = True
    lost_fraction: float = 0.5  # of the tracked keypoints on the robot and implausible
    arm: links.ArmGeometry = field(default_factory=links.ArmGeometry)

    def __post_init__(self):
        problems = []
        for name in ("margin", "position_error", "max_speed", "track_horizon", "reacquire"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0 (got {getattr(self, name)})")
        for name in ("min_confidence", "lost_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"{name} must be in [0, 1] (got {getattr(self, name)})")
        if self.bone_tolerance < 0:
            problems.append(f"bone_tolerance must be >= 0 (got {self.bone_tolerance})")
        if self.bone_warmup < 1 or self.bone_memory < 1:
            problems.append("bone_warmup and bone_memory must be >= 1 frame")
        if problems:
            raise ValueError("; ".join(problems))


DEFAULT_FILTER = FilterConfig()  # every rule on, the documented defaults

# which rules flagged a keypoint (`SelfFilter.flags`), as bits
BY_CONFIDENCE, BY_BONES, BY_MOTION, BY_LOST_FRAME = 1, 2, 4, 8


class SelfFilter:
    """The filter's state for N environments: each keypoint's track (where and when it was
    last passed on) and each bone's estimated length."""

    def __init__(self, n_envs: int, config: FilterConfig | None = None):
        self.config = config or FilterConfig()
        self.n = n_envs
        nb = len(BONES)
        self._track = np.full((n_envs, 17, 3), np.nan)
        self._track_t = np.full((n_envs, 17), np.nan)
        self._seen = np.full((n_envs, 17, 3), np.nan)  # where each was last seen at all
        self._seen_t = np.full((n_envs, 17), np.nan)
        self._fits_since = np.full((n_envs, 17), np.nan)  # removed but fitting the body since
        self._bone = np.full((n_envs, nb), np.nan)
        self._bone_n = np.zeros((n_envs, nb), dtype=np.int64)
        # of the last frame filtered: the keypoints removed, the rules that flagged each
        # keypoint on the robot (BY_* bits), and whether the frame was lost
        self.removed = np.zeros((n_envs, 17), dtype=bool)
        self.flags = np.zeros((n_envs, 17), dtype=np.uint8)
        self.lost = np.zeros(n_envs, dtype=bool)
        self.counters = {"frames": 0, "keypoints": 0, "keypoints_removed": 0, "frames_lost": 0}
        self.any_removed = False  # whether the last frame had a keypoint removed
        self._all = np.arange(n_envs)
        self._frames = 0  # frames with nothing on the robot (a bone sample every few)
        self._marked = False  # the last frame on the robot left removals and flags
        arm = self.config.arm
        # base, shoulder, (elbow lift, 0, 0): the arm's constants for `_near_links`
        self._arm_points = np.array([arm.base, arm.shoulder, (arm.elbow_lift, 0.0, 0.0)])
        self._radii = np.asarray(arm.radii, dtype=np.float64)

    def reset(self, rows) -> None:
        rows = np.atleast_1d(rows)
        self._track[rows] = np.nan
        self._track_t[rows] = np.nan
        self._seen[rows] = np.nan
        self._seen_t[rows] = np.nan
        self._fits_since[rows] = np.nan
        self._bone[rows] = np.nan
        self._bone_n[rows] = 0
        self.removed[rows] = False
        self.flags[rows] = 0
        self.lost[rows] = False

    def apply(
        self,
        rows: np.ndarray,
        keypoints: np.ndarray,
        confidence: np.ndarray,
        t: np.ndarray,
        tcp: np.ndarray,
    ) -> np.ndarray:
        """The frame's keypoints (k, 17, 3; NaN where not tracked) of `rows` at times t (k,)
        with the robot's TCP (k, 3), with the removed ones NaN."""
        c = self.config
        rows = np.asarray(rows)
        t = np.asarray(t, dtype=np.float64)
        kp = np.asarray(keypoints, dtype=np.float64)
        k = len(rows)
        self.counters["frames"] += k
        if k == self.n and (rows == self._all).all():
            rows = slice(None)  # every row in order: work on the state arrays themselves
        seen = np.isfinite(kp).all(axis=-1)
        self.counters["keypoints"] += int(np.count_nonzero(seen))
        near = self._near(kp, tcp)
        self.any_removed = False
        if not near.any():  # the common case: nothing on the robot, everything passed on
            self._pass(rows, kp, t, seen)
            return kp
        bones = length, known, ok, estimate, count = self._bones(rows, kp)
        no = np.zeros((k, 17), dtype=bool)
        low = moved_far = path_ok = no
        if c.confidence:
            low = seen & (np.asarray(confidence) < c.min_confidence)
        if c.motion:
            # on the robot without a track is unproven too: a keypoint is believed there once
            # it was followed there
            track_t = self._track_t[rows]
            moved_far = seen & (
                np.isnan(track_t) | ~self._within_reach(kp, self._track[rows], track_t, t)
            )
        # a keypoint that moved plausibly (or has no track yet): what bones are checked against
        confirmed = seen & ~low & ~moved_far
        bad = known & ~ok
        bone_bad = no
        if c.bones:  # a bone to a keypoint that moved plausibly says which end is wrong
            bone_bad = _to(bad, confirmed) > 0
        suspect = near & (low | bone_bad | moved_far)
        if not suspect.any():  # on the robot, and every keypoint there plausible
            self._pass(rows, kp, t, seen, bones)
            return kp
        self._marked = self.any_removed = True
        # taken back: flagged by the motion rule alone, but on a plausible path of its own
        # and of the right length to the body around it for `reacquire` seconds
        if c.motion:
            path_ok = self._within_reach(kp, self._seen[rows], self._seen_t[rows], t)
        fits = suspect & moved_far & ~low & ~bone_bad & path_ok
        if c.bones:  # of the right length to a neighbour that moved plausibly (or of no
            # length known yet: a keypoint never passed on has no bone estimate)
            measured = np.isfinite(length)
            fits &= (_to(ok, confirmed) > 0) | (
                (_to(measured, confirmed) > 0) & (_to(known, confirmed) == 0)
            )
        start = self._fits_since[rows]
        start = np.where(fits, np.where(np.isnan(start), t[:, None], start), np.nan)
        self._fits_since[rows] = start
        suspect &= ~(fits & (t[:, None] - start >= c.reacquire - 1e-9))
        lost = np.zeros(k, dtype=bool)
        if c.lost_frames:
            tracked = seen.sum(axis=1)
            lost = (tracked > 0) & (suspect.sum(axis=1) > c.lost_fraction * tracked)
        removed = suspect | (lost[:, None] & seen)
        kept = seen & ~removed
        out = np.where(removed[..., None], np.nan, kp)
        self._learn_tracks(rows, kp, t, seen, kept)
        self._learn_bones(rows, kept, length, ok, estimate, count)
        self.flags[rows] = (
            (near & low) * BY_CONFIDENCE
            + (near & bone_bad) * BY_BONES
            + (suspect & moved_far) * BY_MOTION
            + (lost[:, None] & seen) * BY_LOST_FRAME
        ).astype(np.uint8)
        self.removed[rows] = removed
        self.lost[rows] = lost
        self.counters["keypoints_removed"] += int(removed.sum())
        self.counters["frames_lost"] += int(lost.sum())
        return out

    def _pass(self, rows, kp, t, seen, bones=None) -> None:
        """A frame with nothing removed: the tracks moved on, the bones learnt from every
        frame with a keypoint on the robot and from one in `_BONE_EVERY` of the others (the
        estimate changes slowly)."""
        self._learn_tracks(rows, kp, t, seen, seen)
        self._frames += 1
        if bones is None and self._frames % _BONE_EVERY == 0:
            bones = self._bones(rows, kp)
        if bones is not None:
            length, _, ok, estimate, count = bones
            self._learn_bones(rows, seen, length, ok, estimate, count)
        if self._marked:  # what the last frame with a removal left
            self.removed[rows] = False
            self.flags[rows] = 0
            self.lost[rows] = False
            self._fits_since[rows] = np.nan
            self._marked = not isinstance(rows, slice)

    def _bones(self, rows, kp):
        """(length, known, ok) per bone (k, bones), and the estimate and its sample count."""
        c = self.config
        length = np.linalg.norm(kp[:, _A] - kp[:, _B], axis=-1)  # NaN where an end is unseen
        estimate, count = self._bone[rows], self._bone_n[rows]
        if not c.bones:
            none = np.zeros(length.shape, dtype=bool)
            return length, none, none, estimate, count
        known = (count >= c.bone_warmup) & np.isfinite(length)
        tolerance = c.bone_tolerance * estimate + 2 * c.position_error
        ok = known & (np.abs(length - estimate) <= tolerance)
        return length, known, ok, estimate, count

    def _near(self, kp, tcp) -> np.ndarray:
        """(k, 17): the keypoints within `margin` of a link (NaN, or no robot: False), the
        exact test only where a keypoint lies in the box around the arm."""
        c = self.config
        tcp = np.asarray(tcp, dtype=np.float64)
        near = np.empty(kp.shape[:2], dtype=bool)
        _near_links(kp, tcp, self._arm_points, self._radii, c.margin, near)
        return near

    def _within_reach(self, kp, where, when, t) -> np.ndarray:
        """(k, 17): each keypoint is no further from `where` (seen at `when`) than a body part
        moves in the time since; True where there is nothing to compare with."""
        c = self.config
        since = t[:, None] - when
        allowed = 2 * c.position_error + c.max_speed * np.minimum(
            np.maximum(since, 0.0), c.track_horizon
        )
        return ~(np.linalg.norm(kp - where, axis=-1) > allowed)  # NaN compares False

    def _learn_tracks(self, rows, kp, t, seen, kept) -> None:
        """The tracks move on with what is passed on, the paths with everything seen."""
        tt = t[:, None]
        if isinstance(rows, slice):  # in place
            np.copyto(self._track, kp, where=kept[..., None])
            np.copyto(self._track_t, tt, where=kept)
            np.copyto(self._seen, kp, where=seen[..., None])
            np.copyto(self._seen_t, tt, where=seen)
        else:
            self._track[rows] = np.where(kept[..., None], kp, self._track[rows])
            self._track_t[rows] = np.where(kept, tt, self._track_t[rows])
            self._seen[rows] = np.where(seen[..., None], kp, self._seen[rows])
            self._seen_t[rows] = np.where(seen, tt, self._seen_t[rows])

    def _learn_bones(self, rows, kept, length, ok, estimate, count) -> None:
        """The running mean of the bones passed on: those of the right length, all of them
        while they warm up."""
        c = self.config
        learn = kept[:, _A] & kept[:, _B]
        if c.bones:
            learn &= ok | (count < c.bone_warmup)
        count = count + learn
        rate = 1.0 / np.minimum(np.maximum(count, 1), c.bone_memory)
        old = np.where(np.isnan(estimate), length, estimate)
        self._bone[rows] = np.where(learn, old + rate * (length - old), estimate)
        self._bone_n[rows] = count


def _to(flags: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """(k, 17): per keypoint, the number of its bones flagged in `flags` (k, bones) whose other
    end is an anchor (k, 17)."""
    counted_at_a = (flags & anchor[:, _B]).astype(np.float64)  # for end a, when b anchors
    counted_at_b = (flags & anchor[:, _A]).astype(np.float64)
    return counted_at_a @ _END_A + counted_at_b @ _END_B


@njit(cache=True, nogil=True)
def _near_links(kp, tcp, arm, radii, margin, near) -> None:  # pragma: no cover (compiled)
    """near (k, 17) = each keypoint of kp (k, 17, 3) within `margin` of a link of the arm at
    tcp (k, 3): the arithmetic of `links.distance`, operation for operation (so the same
    bits), tried only for a keypoint inside the box around base, shoulder, elbow and TCP.
    arm: base, shoulder, (elbow lift, 0, 0); radii: the links' (3,). One loop instead of
    some thirty numpy calls on arrays of a few elements: the filter's cost per tick."""
    base, shoulder, lift = arm[0], arm[1], arm[2, 0]
    reach = max(radii[0], max(radii[1], radii[2])) + margin
    joint = np.empty((4, 3))
    low = np.empty(3)
    high = np.empty(3)
    for r in range(kp.shape[0]):
        near[r, :] = False
        if np.isnan(tcp[r, 0]) or np.isnan(tcp[r, 1]) or np.isnan(tcp[r, 2]):
            continue  # the robot's position unknown: nothing is near it
        for d in range(3):  # links.joints
            joint[0, d] = base[d]
            joint[1, d] = shoulder[d]
            joint[2, d] = (shoulder[d] + tcp[r, d]) / 2
            joint[3, d] = tcp[r, d]
            low[d] = min(tcp[r, d], min(base[d], shoulder[d])) - reach
            high[d] = max(tcp[r, d], max(base[d], shoulder[d]))
        joint[2, 2] += lift
        high[2] = max(high[2], joint[2, 2])
        for d in range(3):
            high[d] += reach
        for i in range(kp.shape[1]):
            p = kp[r, i]
            if not (
                low[0] <= p[0] <= high[0]
                and low[1] <= p[1] <= high[1]
                and low[2] <= p[2] <= high[2]
            ):
                continue  # outside the box (or NaN)
            best = np.inf
            for li in range(3):
                a, b = joint[li], joint[li + 1]
                ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
                ap0, ap1, ap2 = p[0] - a[0], p[1] - a[1], p[2] - a[2]
                u = (ap0 * ab0 + ap1 * ab1 + ap2 * ab2) / max(
                    ab0 * ab0 + ab1 * ab1 + ab2 * ab2, 1e-12
                )
                u = min(max(u, 0.0), 1.0)
                g0, g1, g2 = ap0 - u * ab0, ap1 - u * ab1, ap2 - u * ab2
                best = min(best, np.sqrt(g0 * g0 + g1 * g1 + g2 * g2) - radii[li])
            near[r, i] = best <= margin
