"""Where the robot's links are, as one capsule per link: the one description of the arm that
the tracker's misidentification (keypoints put on the robot, `feed.py`) and the self-filter
(keypoints on the robot are suspect, `selffilter.py`) both use.

The simulated robot (adapters/sim) and the compliance link (adapters/iiwa_fri) report the TCP,
not the arm's joints, so the arm is derived from the TCP, as an LBR iiwa stands over the part:
a base column from the robot's base (the origin) up to its second joint at 0.36 m, an upper
arm from there to an elbow 0.25 m above the middle of that joint and the TCP, and a forearm
(with the wrist and the gripper) from the elbow down to the TCP. Each link is a capsule: a
segment and a radius. A robot that reports its joints would give the same three segments from
its forward kinematics (`capsules` takes the joint positions).

All functions are vectorised over a batch of environments (rows) and take NaN where the
robot's position is not known (then nothing is near it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArmGeometry:
    base: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the robot's base, robot frame (m)
    shoulder: tuple[float, float, float] = (0.0, 0.0, 0.36)  # an LBR iiwa's second joint
    elbow_lift: float = 0.25  # m: the elbow above the middle of shoulder and TCP
    # m: the capsules' radii, base column, upper arm, forearm with wrist and gripper
    radii: tuple[float, float, float] = (0.08, 0.07, 0.06)

    def __post_init__(self):
        if len(self.radii) != 3 or min(self.radii) < 0:
            raise ValueError(f"radii must be three lengths >= 0 (got {self.radii})")


ARM = ArmGeometry()


def joints(tcp: np.ndarray, arm: ArmGeometry = ARM) -> np.ndarray:
    """(n, 4, 3): the base, the shoulder, the elbow and the TCP of the arm at each TCP (n, 3)."""
    tcp = np.asarray(tcp, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(tcp), 4, 3))
    out[:, 0] = arm.base
    out[:, 1] = arm.shoulder
    out[:, 3] = tcp
    out[:, 2] = (out[:, 1] + tcp) / 2
    out[:, 2, 2] += arm.elbow_lift
    return out


def capsules(points: np.ndarray, arm: ArmGeometry = ARM) -> tuple[np.ndarray, np.ndarray]:
    """(segments (n, 3, 2, 3), radii (3,)) of the arm whose joints are `points` (n, 4, 3):
    base column, upper arm, forearm."""
    segments = np.stack([points[:, :-1], points[:, 1:]], axis=2)
    return segments, np.asarray(arm.radii, dtype=np.float64)


def distance(points: np.ndarray, tcp: np.ndarray, arm: ArmGeometry = ARM) -> np.ndarray:
    """(n, k): each point's (n, k, 3) distance to the surface of the nearest link of the arm at
    `tcp` (n, 3); negative inside a link, NaN where the point or the TCP is unknown."""
    j = joints(tcp, arm)
    a = j[:, None, :-1]  # (n, 1, L, 3): each link's start
    ab = j[:, None, 1:] - a  # and its axis
    ap = points[:, :, None, :] - a  # (n, k, L, 3)
    u = (ap * ab).sum(axis=-1) / np.maximum((ab * ab).sum(axis=-1), 1e-12)
    gap = ap - np.minimum(np.maximum(u, 0.0), 1.0)[..., None] * ab
    return (np.sqrt((gap * gap).sum(axis=-1)) - np.asarray(arm.radii)).min(axis=2)


def link_points(tcp: np.ndarray, k: int, arm: ArmGeometry = ARM) -> np.ndarray:
    """k points (n, k, 3) spread along the upper arm and the forearm, from the shoulder over the
    elbow to the TCP: where a tracker that mistakes the robot's joints for a person's puts
    the keypoints it misplaces."""
    j = joints(tcp, arm)
    shoulder, elbow, tcp = j[:, 1], j[:, 2], j[:, 3]
    s = (np.arange(k) + 1.0) / k * 2.0  # 0..2: shoulder-elbow, then elbow-TCP
    first = s <= 1.0
    a = np.where(first, s, s - 1.0)[None, :, None]
    start = np.where(first[None, :, None], shoulder[:, None, :], elbow[:, None, :])
    end = np.where(first[None, :, None], elbow[:, None, :], tcp[:, None, :])
    return start + a * (end - start)


def along(tcp: np.ndarray, s: np.ndarray, arm: ArmGeometry = ARM) -> np.ndarray:
    """(n, k, 3): the points at arc lengths `s` (n, k) from the TCP back along the arm's axis
    (forearm, upper arm, base column), and on down below the base where s runs past it."""
    j = joints(tcp, arm)[:, ::-1]  # TCP, elbow, shoulder, base
    seg = j[:, 1:] - j[:, :-1]  # (n, 3, 3)
    lengths = np.linalg.norm(seg, axis=2)  # (n, 3)
    ends = np.cumsum(lengths, axis=1)  # (n, 3)
    s = np.maximum(np.asarray(s, dtype=np.float64), 0.0)
    starts = ends - lengths
    which = np.minimum((s[:, :, None] >= ends[:, None, :]).sum(axis=2), 2)  # (n, k)
    rows = np.arange(len(j))[:, None]
    frac = (s - starts[rows, which]) / np.maximum(lengths[rows, which], 1e-12)
    return j[rows, which] + frac[..., None] * seg[rows, which]


def lateral(tcp: np.ndarray, arm: ArmGeometry = ARM) -> np.ndarray:
    """(n, 3): the horizontal unit vector across the arm (normal to the vertical plane through
    its base and the TCP), pointing to the robot's left of the arm."""
    tcp = np.asarray(tcp, dtype=np.float64).reshape(-1, 3)
    d = tcp[:, :2] - np.asarray(arm.base[:2])
    norm = np.hypot(d[:, 0], d[:, 1])
    out = np.zeros_like(tcp)
    out[:, 0] = np.where(norm > 1e-9, -d[:, 1] / np.maximum(norm, 1e-12), 0.0)
    out[:, 1] = np.where(norm > 1e-9, d[:, 0] / np.maximum(norm, 1e-12), 1.0)
    return out
