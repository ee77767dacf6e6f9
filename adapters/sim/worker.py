"""The worker: a kinematic body whose 17 COCO keypoints the skeleton feed tracks; it reaches
for the table while it stands and lets its arms hang while it walks.

Paper section 5: the worker starts behind the robot (point 1), walks to its left or right
(points 2, 3) at a random tick, and may switch sides, or switch the HRI mode, during the
disassembly. Everything is vectorised over the batch of environments.

A switch happens while the robot extracts: once the extraction progress passes a threshold
drawn per episode (from `switch_progress`), so that it falls mid-extraction whatever the
robot's speed. A side switch walks in front of the robot, through `CROSSING`, keeping clear of
the TCP; a mode switch is immediate.

A reach (scenario key `reach`, or `WorkerConfig.p_reach`) is the worker putting a hand on the
robot mid-extraction, as a body does it: it stops where it is, leans over the table and
moves the hand nearer the robot onto the gripper (a point of the robot's forearm, 6 cm from
the TCP), in `reach_time`, keeping every bone's length (the arm by two-link inverse
kinematics). The model's safety condition exists for this; the tracker's self-filter must
not hide it (docs/skeleton.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cep_supervisor.adapters.camera_skeleton import links
from cep_supervisor.adapters.camera_skeleton.coco import STANDING, WALKING

from . import scene

_count = np.count_nonzero

FLOOR_Z = -0.9  # the floor, below the table top on which the robot stands
SPOTS = {"behind": (-0.45, 0.0), "left": (0.45, 0.55), "right": (0.45, -0.55)}
CROSSING = (0.15, 0.0)  # the waypoint of a walk from one side to the other
FACING = scene.BASE_CENTRE  # a standing worker faces the part; a walking one, its way
TURN_RATE = 4.0  # rad/s
# the body's keypoints (worker frame, z from the table top): standing at the table, walking
_POSES = np.stack([STANDING, WALKING]) + np.array([0.0, 0.0, FLOOR_Z])

SIDES = {"left": 1, "right": -1}
MODES = {"cooperative": 0, "collaborative": 1}

# Named scenarios fix everything but the timing; `None` draws it all from WorkerConfig.
SCENARIOS = {
    "cooperative-left": dict(side="left", mode="cooperative"),
    "cooperative-right": dict(side="right", mode="cooperative"),
    "collaborative-left": dict(side="left", mode="collaborative"),
    "collaborative-right": dict(side="right", mode="collaborative"),
    "switch-side": dict(side="left", mode="cooperative", switch_side=True),
    "switch-mode": dict(side="left", mode="cooperative", switch_mode=True),
}
for _spec in SCENARIOS.values():
    _spec.setdefault("switch_side", False)
    _spec.setdefault("switch_mode", False)

# Not among SCENARIOS (those the expert solves): the worker reaches onto the robot mid-
# extraction, and the episode must end on the model's safety condition.
REACH_IN = dict(side="left", mode="cooperative", switch_side=False, switch_mode=False, reach=True)

HIP_CENTRE_Z = float(STANDING[11, 2] + FLOOR_Z)  # the lean's axis, worker frame
UPPER_BODY = np.arange(11)  # head, shoulders, arms: what a lean moves
ARM_CHAINS = ((5, 7, 9), (6, 8, 10))  # shoulder, elbow, wrist: left, right
GRIP = 0.06  # m from the TCP along the robot's forearm: where a reaching hand takes hold


@dataclass(frozen=True)
class WorkerConfig:
    choose_tick: tuple[int, int] = (10, 100)  # the tick the worker leaves point 1, uniform
    speed: float = 1.5  # m/s walking
    p_collaborative: float = 0.5
    p_switch_side: float = 0.15
    p_switch_mode: float = 0.15
    switch_progress: tuple[float, float] = (0.02, 0.2)  # extraction progress at a switch
    p_reach: float = 0.0  # probability that the worker reaches onto the robot (a reach)
    reach_time: float = 0.5  # s: from the first move to the hand on the gripper
    reach_lean: float = 0.8  # rad: how far the upper body leans over the table


class Worker:
    """The worker of N environments. `keypoints` is (N, 17, 3) in the robot frame."""

    def __init__(self, n_envs: int, config: WorkerConfig | None = None, dt: float = 0.01):
        self.config = config or WorkerConfig()
        self.n = n_envs
        self.step_length = self.config.speed * dt
        self.position = np.tile(SPOTS["behind"], (n_envs, 1)).astype(float)
        self.yaw = np.zeros(n_envs)  # heading, rad from +x
        self.turn = TURN_RATE * dt
        self.route = np.zeros((n_envs, 2, 2))  # the waypoints of the current walk
        self.leg = np.zeros(n_envs, dtype=np.int64)  # the waypoint it walks to
        self.legs = np.zeros(n_envs, dtype=np.int64)  # waypoints on the route; 0: standing
        self.side = np.zeros(n_envs, dtype=np.int64)  # +1 left, -1 right: where it goes
        self.mode = np.zeros(n_envs)  # 0 cooperative, 1 collaborative
        self.choose_tick = np.zeros(n_envs, dtype=np.int64)
        self.switch_side_at = np.full(n_envs, np.inf)  # progress that triggers a side switch
        self.switch_mode_at = np.full(n_envs, np.inf)
        self.reach_at = np.full(n_envs, np.inf)  # progress at which the worker reaches
        self.reach = np.zeros(n_envs)  # 0..1: how far the reach has gone
        self.dt = dt
        self._grip = np.full((n_envs, 3), np.nan)  # where the reaching hand goes
        self.keypoints = np.zeros((n_envs, 17, 3))
        self.target = np.zeros((n_envs, 2))
        self._still = np.ones(n_envs, dtype=bool)  # standing, facing the part: nothing moves
        self._next_at = np.full(n_envs, np.inf)  # the earliest threshold of a switch or reach
        self._reaching = False  # some row's reach has begun (`reach` > 0)
        self._pose()

    # ---------------------------------------------------------------------------------- reset
    def reset(self, rows, rng: np.random.Generator, scenario: dict | None = None) -> None:
        """Draw the episode of each row: side, mode, when it leaves, whether it switches.
        `scenario` (one of SCENARIOS, or a dict with those keys) fixes what it names."""
        rows = np.atleast_1d(rows)
        c = self.config
        k = len(rows)
        spec = scenario or {}
        side = np.full(k, SIDES[spec["side"]]) if "side" in spec else rng.choice([1, -1], size=k)
        mode = (
            np.full(k, MODES[spec["mode"]], dtype=float)
            if "mode" in spec
            else (rng.random(k) < c.p_collaborative).astype(float)
        )
        switch_side = (
            np.full(k, bool(spec["switch_side"]))
            if "switch_side" in spec
            else rng.random(k) < c.p_switch_side
        )
        switch_mode = (
            np.full(k, bool(spec["switch_mode"]))
            if "switch_mode" in spec
            else rng.random(k) < c.p_switch_mode
        )
        self.position[rows] = SPOTS["behind"]
        self.yaw[rows] = np.arctan2(FACING[1] - SPOTS["behind"][1], FACING[0] - SPOTS["behind"][0])
        self.legs[rows] = 0
        self.leg[rows] = 0
        self.side[rows] = side
        self.mode[rows] = mode
        self.choose_tick[rows] = rng.integers(c.choose_tick[0], c.choose_tick[1] + 1, size=k)
        self.switch_side_at[rows] = np.where(
            switch_side, rng.uniform(*c.switch_progress, k), np.inf
        )
        self.switch_mode_at[rows] = np.where(
            switch_mode, rng.uniform(*c.switch_progress, k), np.inf
        )
        # drawn only where a reach can happen, so that other episodes draw as before
        if "reach" in spec:
            reach = np.full(k, bool(spec["reach"]))
        elif c.p_reach:
            reach = rng.random(k) < c.p_reach
        else:
            reach = np.zeros(k, dtype=bool)
        self.reach_at[rows] = (
            np.where(reach, rng.uniform(*c.switch_progress, k), np.inf) if reach.any() else np.inf
        )
        self.reach[rows] = 0.0
        self._grip[rows] = np.nan
        self._still[rows] = True
        self._update_next()
        self._reaching = bool(_count(self.reach > 0))
        self._pose(rows)

    # ----------------------------------------------------------------------------------- step
    def step(self, tick: np.ndarray, progress: np.ndarray, tcp: np.ndarray | None = None) -> None:
        """Advance every worker by one tick; `tick` is each episode's step, `progress` the
        robot's extraction progress, `tcp` (N, 3) where the robot is (for a reach)."""
        leave = tick == self.choose_tick
        if _count(leave):
            self._walk(leave, self.side[leave], crossing=False)
        # switches and reaches: once the worker has left point 1 and the extraction passed the
        # threshold (the earliest of a row's thresholds first: on most ticks none is due)
        due = (progress >= self._next_at) & (tick >= self.choose_tick)
        if _count(due):
            self._events(tick, progress)
        if _count(self._still) < self.n:
            self._move(np.flatnonzero(~self._still))
        if not self._reaching:
            return
        reaching = np.flatnonzero(self.reach > 0)
        if len(reaching) and tcp is not None:
            self.reach[reaching] = np.minimum(
                self.reach[reaching] + self.dt / self.config.reach_time, 1.0
            )
            self._grip[reaching] = links.along(tcp[reaching], np.full((len(reaching), 1), GRIP))[
                :, 0
            ]
            self._pose(reaching)

    def _events(self, tick: np.ndarray, progress: np.ndarray) -> None:
        """The switches and reaches whose threshold the extraction passed at this tick."""
        switch = (progress >= self.switch_side_at) & (tick >= self.choose_tick)
        if _count(switch):
            self.side[switch] *= -1
            self.switch_side_at[switch] = np.inf
            self._walk(switch, self.side[switch], crossing=True)
        flip = (progress >= self.switch_mode_at) & (tick >= self.choose_tick)
        if _count(flip):
            self.mode[flip] = 1.0 - self.mode[flip]
            self.switch_mode_at[flip] = np.inf
        reach = (progress >= self.reach_at) & (tick >= self.choose_tick)
        if _count(reach):  # it stops where it is and reaches
            self.reach_at[reach] = np.inf
            self.legs[reach] = 0
            self.reach[reach] = 1e-9
            self._still[reach] = False
            self._reaching = True
        self._update_next()

    def _update_next(self) -> None:
        np.minimum(np.minimum(self.switch_side_at, self.switch_mode_at), self.reach_at,
                   out=self._next_at)  # fmt: skip

    def _walk(self, rows: np.ndarray, side: np.ndarray, crossing: bool) -> None:
        spot = np.where(side[:, None] > 0, SPOTS["left"], SPOTS["right"])
        self.route[rows, 0] = CROSSING if crossing else spot
        self.route[rows, 1] = spot
        self.leg[rows] = 0
        self.legs[rows] = 2 if crossing else 1
        self._still[rows] = False

    def _move(self, rows: np.ndarray) -> None:
        """One tick of the rows that walk or turn: a step towards the next waypoint, a turn
        towards the heading (the way it walks, or the part once it stands)."""
        pos = self.position[rows]
        legs = self.legs[rows]
        walking = legs > 0
        delta = self.route[rows, np.minimum(self.leg[rows], 1)] - pos
        dist = np.hypot(delta[:, 0], delta[:, 1])
        stride = np.where(walking, np.minimum(dist, self.step_length), 0.0)
        pos += delta * (stride / np.maximum(dist, 1e-12))[:, None]
        leg = self.leg[rows] + (walking & (dist <= self.step_length))
        legs = np.where(leg >= legs, 0, legs)  # the last waypoint reached: standing
        heading = np.where(
            legs > 0,
            np.arctan2(delta[:, 1], delta[:, 0]),
            np.arctan2(FACING[1] - pos[:, 1], FACING[0] - pos[:, 0]),
        )
        error = (heading - self.yaw[rows] + np.pi) % (2 * np.pi) - np.pi
        self.yaw[rows] += np.minimum(np.maximum(error, -self.turn), self.turn)
        self.position[rows] = pos
        self.leg[rows] = leg
        self.legs[rows] = legs
        self._still[rows] = (legs == 0) & (np.abs(error) <= self.turn) & (self.reach[rows] == 0)
        self._pose(rows)

    def _pose(self, rows=None) -> None:
        """Place the keypoints of the rows' bodies, and their place target."""
        rows = slice(None) if rows is None else rows
        pos = self.position[rows]
        c, s = np.cos(self.yaw[rows])[:, None], np.sin(self.yaw[rows])[:, None]
        body = _POSES[(self.legs[rows] > 0).astype(np.int64)]  # (k, 17, 3)
        kp = self.keypoints[rows]
        kp[..., 0] = pos[:, :1] + c * body[..., 0] - s * body[..., 1]
        kp[..., 1] = pos[:, 1:] + s * body[..., 0] + c * body[..., 1]
        kp[..., 2] = body[..., 2]
        reaching = self.reach[rows] > 0
        if _count(reaching):
            kp[reaching] = self._reached(np.flatnonzero(reaching), pos, c, s, body, rows)
        self.keypoints[rows] = kp
        # the place target: the cube on the side opposite the worker (NaN while the worker
        # stands straight behind the robot, on neither side)
        y = pos[:, 1:]
        target = np.where(y > 0, scene.TARGETS["right"], scene.TARGETS["left"])
        target[y[:, 0] == 0] = np.nan
        self.target[rows] = target

    def _reached(self, which, pos, c, s, body, rows) -> np.ndarray:
        """The keypoints (m, 17, 3) of the rows `which` (indices into the posed rows) during a
        reach: the upper body leaned about the hips by `reach * reach_lean`, the arm nearer
        the gripper stretched towards it by two-link inverse kinematics."""
        idx = np.arange(self.n)[rows][which]
        r = self.reach[idx]
        ease = 0.5 - 0.5 * np.cos(np.pi * r)  # starts and stops gently
        lean = ease * self.config.reach_lean
        local = body[which].copy()  # worker frame
        dx = local[:, UPPER_BODY, 0]
        dz = local[:, UPPER_BODY, 2] - HIP_CENTRE_Z
        cl, sl = np.cos(lean)[:, None], np.sin(lean)[:, None]
        local[:, UPPER_BODY, 0] = dx * cl + dz * sl
        local[:, UPPER_BODY, 2] = HIP_CENTRE_Z - dx * sl + dz * cl
        cw, sw, p = c[which], s[which], pos[which]
        out = np.empty_like(local)
        out[..., 0] = p[:, :1] + cw * local[..., 0] - sw * local[..., 1]
        out[..., 1] = p[:, 1:] + sw * local[..., 0] + cw * local[..., 1]
        out[..., 2] = local[..., 2]
        grip = self._grip[idx]
        if np.isnan(grip).any():  # not placed yet (the tick the reach starts)
            return out
        chains = np.array(ARM_CHAINS)  # (2, 3)
        shoulders = out[:, chains[:, 0]]  # (m, 2, 3)
        arm = np.argmin(np.linalg.norm(shoulders - grip[:, None], axis=2), axis=1)
        sh, el, wr = (chains[arm, j] for j in range(3))
        m = np.arange(len(idx))
        upper = np.linalg.norm(STANDING[sh] - STANDING[el], axis=1)
        fore = np.linalg.norm(STANDING[el] - STANDING[wr], axis=1)
        hand = out[m, wr] + ease[:, None] * (grip - out[m, wr])
        elbow, wrist = _two_link(out[m, sh], hand, upper, fore)
        out[m, el] = elbow
        out[m, wr] = wrist
        return out

    def describe(self, rows) -> list[str]:
        """A scenario label for each row's episode, from what was drawn at its reset (e.g.
        "collaborative-left" or "cooperative-right+switch-side")."""
        out = []
        for i in np.atleast_1d(rows):
            label = ("collaborative" if self.mode[i] else "cooperative") + (
                "-left" if self.side[i] > 0 else "-right"
            )
            if np.isfinite(self.switch_side_at[i]):
                label += "+switch-side"
            if np.isfinite(self.switch_mode_at[i]):
                label += "+switch-mode"
            if np.isfinite(self.reach_at[i]) or self.reach[i] > 0:
                label += "+reach"
            out.append(label)
        return out


def _two_link(shoulder, target, upper, fore):
    """(elbow, wrist), (m, 3) each: an arm of the given segment lengths (m,) from `shoulder`
    reaching for `target` (as far as it goes), the elbow hanging below the line."""
    d = target - shoulder
    dist = np.linalg.norm(d, axis=1)
    u = d / np.maximum(dist, 1e-9)[:, None]
    reach = np.clip(dist, np.abs(upper - fore) + 1e-6, upper + fore - 1e-6)
    cos_a = (upper**2 + reach**2 - fore**2) / (2 * upper * reach)
    sin_a = np.sqrt(np.maximum(1.0 - cos_a**2, 0.0))
    down = np.array([0.0, 0.0, -1.0])
    v = down - (u @ down)[:, None] * u
    v /= np.maximum(np.linalg.norm(v, axis=1), 1e-9)[:, None]
    elbow = shoulder + upper[:, None] * (cos_a[:, None] * u + sin_a[:, None] * v)
    wrist = shoulder + reach[:, None] * u
    return elbow, wrist
