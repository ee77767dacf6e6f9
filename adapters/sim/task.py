"""The HRI disassembly task for N environments: physics and worker together, read out as the
supervisor's sample fields (docs/simulation.md) and as the agent's observation (paper eq. 12).

No supervisor here: `env.py` puts one around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cep_supervisor.adapters.camera_skeleton.feed import CameraSkeleton, FaultConfig
from cep_supervisor.adapters.camera_skeleton.selffilter import FilterConfig

from .physics import CONTROL_DT, Physics, PhysicsConfig
from .worker import SCENARIOS, Worker, WorkerConfig

OBSERVATION_SIZE = 3 + 3 + 3 + 17 * 3 + 2 + 1 + 1 + 1  # = 65

# The observation's layout (paper eq. 12), as slices of the vector.
OBS = {
    "tcp": slice(0, 3),  # TCP relative to its position at the episode's start
    "tcp_prev": slice(3, 6),  # the same, one tick earlier
    "force": slice(6, 9),  # contact force on the peg (N)
    "keypoints": slice(9, 60),  # each keypoint relative to the TCP, 17 x (x, y, z)
    "target": slice(60, 62),  # the place target relative to the TCP (x, y)
    "t_ep": slice(62, 63),  # elapsed fraction of the episode
    "progress": slice(63, 64),  # extraction progress 0..1
    "hri_mode": slice(64, 65),  # 0 cooperative, 1 collaborative
}


class SkeletonFeed(Protocol):
    """Turns the worker's ground-truth keypoints into what the tracker reports (NaN where it
    lost them): `camera_skeleton.CameraSkeleton` and the feeds built on it."""

    def reset(self, rows: np.ndarray, rng: np.random.Generator) -> None: ...

    def observe(
        self, truth: np.ndarray, rows: np.ndarray, t: np.ndarray, tcp: np.ndarray
    ) -> np.ndarray: ...


@dataclass(frozen=True)
class TaskConfig:
    max_steps: int = 1000  # ticks per episode: t_ep = step / max_steps
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    worker: WorkerConfig = field(default_factory=WorkerConfig)
    # the tracker's faults (docs/skeleton.md: noise up to 0.02 m per axis); None: ground truth
    skeleton: FaultConfig | None = field(default_factory=FaultConfig)
    # the feed's robot self-filter (docs/skeleton.md); None: off
    self_filter: FilterConfig | None = field(default_factory=FilterConfig)


def scenario_spec(scenario) -> dict | None:
    """A scenario given by name (one of worker.SCENARIOS) or as a dict of its keys."""
    if scenario is None or isinstance(scenario, dict):
        return scenario
    try:
        return SCENARIOS[scenario]
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r}; one of {', '.join(SCENARIOS)}") from None


class HriTask:
    """N environments of the task. After `reset` or `step`, `fields()` and `observation()`
    describe the current sample of every row."""

    def __init__(
        self,
        n_envs: int,
        config: TaskConfig | None = None,
        skeleton_feed: SkeletonFeed | None = None,
        physics=None,
    ):
        self.config = config or TaskConfig()
        self.n = n_envs
        # the MuJoCo scenes, or anything with their interface (the robot link of iiwa_fri)
        self.physics = physics if physics is not None else Physics(n_envs, self.config.physics)
        self.worker = Worker(n_envs, self.config.worker, CONTROL_DT)
        if skeleton_feed is None and self.config.skeleton is not None:
            skeleton_feed = CameraSkeleton(
                n_envs, self.config.skeleton, CONTROL_DT, self_filter=self.config.self_filter
            )
        self.skeleton_feed = skeleton_feed
        self.step_count = np.zeros(n_envs, dtype=np.int64)
        self.episode = np.full(n_envs, -1, dtype=np.int64)
        self.seq = np.full(n_envs, -1, dtype=np.int64)
        self.tcp_prev = np.zeros((n_envs, 3))
        self.action = np.zeros((n_envs, 2))  # the action executed to reach this sample
        self.keypoints = np.zeros((n_envs, 17, 3))  # as tracked (NaN where lost)
        # each keypoint relative to the TCP, as last tracked: the agent's view of the worker
        self._last_seen = np.zeros((n_envs, 17, 3))
        self._all = np.arange(n_envs)

    def reset(self, rows, rng: np.random.Generator, scenario=None) -> None:
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        lo, hi = self.config.physics.friction
        self.physics.reset(rows, rng.uniform(lo, hi, len(rows)))
        self.worker.reset(rows, rng, scenario_spec(scenario))
        if self.skeleton_feed is not None:
            self.skeleton_feed.reset(rows, rng)
        self.step_count[rows] = 0
        self.episode[rows] += 1
        self.seq[rows] += 1
        self.tcp_prev[rows] = self.physics.tcp[rows]
        self.action[rows] = 0.0
        self._last_seen[rows] = 0.0  # nothing seen yet in this episode
        self._track(rows)

    def step(self, action: np.ndarray) -> None:
        """Execute one action (N, 2) in every row."""
        self.tcp_prev[:] = self.physics.tcp
        self.action[:] = action
        self.physics.step(action)
        self.step_count += 1
        self.seq += 1
        self.worker.step(self.step_count, self.physics.progress, self.physics.tcp)
        self._track(None)

    def _track(self, rows) -> None:
        """The keypoints the tracker reports for `rows` (all by default) at this tick."""
        every = rows is None  # all rows, in order: slices, not copies by index
        rows = slice(None) if every else rows
        truth = self.worker.keypoints.copy() if every else self.worker.keypoints[rows]
        tcp = self.physics.tcp.copy() if every else self.physics.tcp[rows]
        if self.skeleton_feed is None:
            self.keypoints[rows] = truth
        else:
            self.keypoints[rows] = self.skeleton_feed.observe(
                truth, self._all if every else rows, self.step_count[rows] * CONTROL_DT, tcp
            )
        # what the agent sees: each keypoint relative to the TCP, the last tracked one held
        rel = self.keypoints[rows] - tcp[:, None, :]
        if every:
            np.copyto(self._last_seen, rel, where=~np.isnan(rel))
        else:
            self._last_seen[rows] = np.where(np.isnan(rel), self._last_seen[rows], rel)

    # --------------------------------------------------------------------------------- views
    @property
    def t(self) -> np.ndarray:
        return self.step_count * CONTROL_DT

    def fields(self) -> dict[str, np.ndarray]:
        """The sample fields the HRI model reads (docs/simulation.md), (N, ...) each."""
        return {
            "tcp": self.physics.tcp,
            "tcp_prev": self.tcp_prev,
            "force": self.physics.force,
            "keypoints": self.keypoints,
            "target": self.worker.target,
            "hri_mode": self.worker.mode,
            "progress": self.physics.progress,
            "t_ep": self.step_count / self.config.max_steps,
        }

    def observation(self) -> np.ndarray:
        """Paper eq. 12 for every row, (N, 65) float32. Lost keypoints keep their last tracked
        position (relative to the TCP); an unknown target reads as 0."""
        tcp = self.physics.tcp
        start = self.physics.start
        out = np.empty((self.n, OBSERVATION_SIZE), dtype=np.float32)
        out[:, 0:3] = tcp - start
        out[:, 3:6] = self.tcp_prev - start
        out[:, 6:9] = self.physics.force
        out[:, 9:60] = self._last_seen.reshape(self.n, -1)
        out[:, 60:62] = self.worker.target - tcp[:, :2]
        out[:, 62] = self.step_count / self.config.max_steps
        out[:, 63] = self.physics.progress
        out[:, 64] = self.worker.mode
        target = out[:, 60:62]
        target[target != target] = 0.0  # NaN: no target yet
        return out
