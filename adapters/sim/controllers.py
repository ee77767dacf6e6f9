"""Two reference controllers that act on the agent's observation (paper eq. 12), for a batch:
a scripted expert that solves every scenario, and a random policy.

The expert does what the reference model rewards: it holds still while the worker is behind
the robot; then extracts along y, away from the worker in cooperative mode and towards it in
collaborative mode, following the worker and the mode when they change (it waits while the
worker crosses in front of the robot and its side is unclear); after a cooperative extraction
it carries the peg to the place target. It reads the worker as the supervisor does, from the
keypoint nearest the TCP.
"""

from __future__ import annotations

import numpy as np

from .task import OBS

CLEAR = 0.115  # |displacement| at which the peg is clear of the slot (0.11) with a margin
UNSURE = 0.1  # m: a worker whose nearest keypoint is this close to y = 0 is changing sides


class ScriptedExpert:
    """speed: m per tick along the slot; place_speed: m per tick towards the place target;
    wrong_way: extract towards the worker in cooperative mode too (the mistake the reference
    model must catch, for the failing recording)."""

    def __init__(
        self,
        tcp_start,
        speed: float = 0.002,
        place_speed: float = 0.003,
        wrong_way: bool = False,
    ):
        self.tcp_start = np.asarray(tcp_start, dtype=np.float64).reshape(-1, 3)
        self.speed = speed
        self.place_speed = place_speed
        self.wrong_way = wrong_way

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.atleast_2d(obs).astype(np.float64)
        n = len(obs)
        tcp_rel = obs[:, OBS["tcp"]]
        tcp = self.tcp_start + tcp_rel
        kp = obs[:, OBS["keypoints"]].reshape(n, 17, 3)
        nearest = kp[np.arange(n), np.argmin(np.einsum("nkd,nkd->nk", kp, kp), axis=1)]
        nearest_abs = tcp + nearest
        behind = nearest_abs[:, 0] < 0.0
        side = np.where(nearest_abs[:, 1] > 0.0, 1.0, -1.0)  # +1: worker on the left
        collaborative = obs[:, OBS["hri_mode"]][:, 0] > 0.5
        direction = np.where(collaborative | self.wrong_way, side, -side)  # along y
        disp = tcp_rel[:, 1]
        extracted = (~collaborative) & (direction * disp >= CLEAR)
        action = np.zeros((n, 2))
        # extract (or come back and extract the other way after a switch)
        action[:, 1] = direction * self.speed
        # hold x on the slot's axis while in it
        action[:, 0] = np.clip(-tcp_rel[:, 0], -self.speed, self.speed)
        # place: straight to the cube, slowing down on it
        to_target = obs[:, OBS["target"]]
        dist = np.hypot(to_target[:, 0], to_target[:, 1])
        step = np.minimum(self.place_speed, dist) / np.maximum(dist, 1e-9)
        action[extracted] = to_target[extracted] * step[extracted, None]
        action[behind | (~extracted & (np.abs(nearest_abs[:, 1]) < UNSURE))] = 0.0
        return action.astype(np.float32)


class RandomPolicy:
    """Uniform actions within the action bounds."""

    def __init__(self, low, high, rng: np.random.Generator):
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.rng = rng

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        n = len(np.atleast_2d(obs))
        return self.rng.uniform(self.low, self.high, (n, len(self.low))).astype(np.float32)


__all__ = ["RandomPolicy", "ScriptedExpert"]
