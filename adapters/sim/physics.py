"""MuJoCo physics of N independent HRI scenes, stepped one control tick at a time.

Each environment has its own MjModel (its own peg-base friction) and MjData; MuJoCo steps them
one after the other, everything around the step (the controller's setpoints, the measured TCP,
forces and progress) is computed for the whole batch with numpy.

The controller (scene.Controller) moves a setpoint by the action (Δx, Δy) each tick:
- components smaller than `deadband` are dropped, so a policy can hold still; larger ones are
  clipped to `max_step`, and the setpoint is kept inside the workspace and within `max_lead` of
  the TCP;
- the setpoint ramps over the tick's substeps, with the matching velocity as feed-forward.

Friction: MuJoCo's soft contacts make a body that slides with friction hop off the surface
(its convex contact model separates a sliding contact at about mu times the sliding speed). So
contacts here are frictionless and the peg-slot friction is Coulomb friction on the peg's y
joint (`frictionloss`), set each tick to mu times the normal force that the slot's floor and
walls exert on the peg at the end of the previous tick. Out of the slot there is no normal
force and so no friction. The measured force is the total constraint force on the peg from the
base (normal and friction), plus any force applied to the peg from outside (MuJoCo's
`xfrc_applied`: a collision, a push), in the robot frame, in newtons.

The reported TCP has a deadband too: it changes only once the TCP has moved more than
`report_deadband` from the last reported position (0.05 mm, below the repeatability of an LBR
iiwa), so a TCP at rest reads exactly still.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from . import scene

_count = np.count_nonzero

CONTROL_DT = 0.01  # s: the model's dt (one tick)
WORKSPACE_LOW = np.array([0.35, -0.4])
WORKSPACE_HIGH = np.array([0.9, 0.4])


@dataclass(frozen=True)
class PhysicsConfig:
    tolerance: float = 1e-3  # m: the slot's clearance around the peg along x
    friction: tuple[float, float] = (0.0, 0.1)  # peg-base friction, drawn per episode
    controller: scene.Controller = field(default_factory=scene.Controller)
    deadband: float = 1e-4  # m: action components below this are dropped
    max_step: float = 0.0025  # m per tick, per component: 0.25 m/s, the reduced speed of
    # collaborative operation (ISO 10218-1 / ISO/TS 15066)
    report_deadband: float = 5e-5  # m


def moved_setpoint(setpoint, action, current, low, high, config: PhysicsConfig) -> np.ndarray:
    """The setpoints (N, 2, relative to the start) after one tick of `action` (N, 2): each
    component clipped to `max_step`, dropped below `deadband`, and the setpoint kept inside
    [low, high] (the workspace) and within `max_lead` of the TCP at `current`. The robot link's
    controller end moves its setpoint by the same rule (adapters/iiwa_fri/link.py)."""
    delta = np.minimum(np.maximum(action, -config.max_step), config.max_step)
    delta[np.abs(delta) < config.deadband] = 0.0
    lead = config.controller.max_lead
    low = np.maximum(low, current - lead)
    high = np.minimum(high, current + lead)
    return np.minimum(np.maximum(setpoint + delta, low), high)


class Physics:
    """N MuJoCo scenes. Arrays are (N, ...) and always describe the end of the last tick."""

    def __init__(self, n_envs: int, config: PhysicsConfig | None = None):
        self.config = config or PhysicsConfig()
        self.n = n_envs
        base = scene.build_model(self.config.tolerance, self.config.controller)
        self.models = [base] + [
            scene.build_model(self.config.tolerance, self.config.controller)
            for _ in range(n_envs - 1)
        ]
        self.datas = [mujoco.MjData(m) for m in self.models]
        site, body = base.site("tcp").id, base.body("tcp").id
        # each scene's arrays that a tick reads and writes, as views taken once (MjData makes
        # a new array object at each attribute read): ctrl, TCP site, constraint force, push
        self._io = [
            (d.ctrl, d.site_xpos[site], d.qfrc_constraint[:3], d.xfrc_applied[body, :3])
            for d in self.datas
        ]
        self._frictionloss = [m.dof_frictionloss for m in self.models]
        self.substeps = max(1, round(CONTROL_DT / base.opt.timestep))
        self._site = site
        self._body = body
        self._y_dof = base.joint("y").dofadr[0]
        self._worker = base.body("worker").mocapid[0]
        self.start = np.zeros((n_envs, 3))  # TCP at the start of the episode
        self.tcp = np.zeros((n_envs, 3))  # reported (deadband) TCP
        self.tcp_true = np.zeros((n_envs, 3))
        self.force = np.zeros((n_envs, 3))
        self.friction = np.zeros(n_envs)
        self.progress = np.zeros(n_envs)
        self._low = np.zeros((n_envs, 2))  # the workspace, relative to the start
        self._high = np.zeros((n_envs, 2))
        self.setpoint = np.zeros((n_envs, 2))  # relative to the start (the joints' zero)
        self.executed = np.zeros((n_envs, 2))  # the setpoint motion of the last tick
        # the ramp of one tick: fraction of the tick's motion at the middle of each substep
        self._ramp = ((np.arange(self.substeps) + 0.5) / self.substeps)[None, :, None]

    # ---------------------------------------------------------------------------------- reset
    @property
    def reach(self) -> float:
        """The largest action component the controller executes in one tick (m); the rest of
        the action space moves the TCP no further."""
        return self.config.max_step

    def reset(self, rows, friction: np.ndarray) -> None:
        """Put the peg back in the middle of the slot, at rest, with the given friction."""
        for i, mu in zip(np.atleast_1d(rows), np.atleast_1d(friction), strict=True):
            m, d = self.models[i], self.datas[i]
            mujoco.mj_resetData(m, d)
            d.ctrl[:] = 0.0
            m.dof_frictionloss[self._y_dof] = 0.0
            mujoco.mj_step(m, d, nstep=40)  # settle onto the slot's floor (0.2 s)
            self.friction[i] = mu
            self._measure(i)
            self._set_friction((i,))
            self.start[i] = self.tcp_true[i]
            self.tcp[i] = self.tcp_true[i]
            self.setpoint[i] = 0.0
            self.executed[i] = 0.0
        self._low[rows] = WORKSPACE_LOW - self.start[rows, :2]
        self._high[rows] = WORKSPACE_HIGH - self.start[rows, :2]
        self._update_progress()

    # ----------------------------------------------------------------------------------- step
    def step(self, action: np.ndarray) -> None:
        """One control tick for every environment: move the setpoints by `action` (N, 2)."""
        c = self.config
        offset = self.setpoint
        current = self.tcp_true[:, :2] - self.start[:, :2]
        target = moved_setpoint(offset, action, current, self._low, self._high, c)
        delta = target - offset
        velocity = delta / CONTROL_DT
        ramp = offset[:, None, :] + self._ramp * delta[:, None, :]  # (N, substeps, 2)
        tcp, force = self.tcp_true, self.force
        for i, (m, d) in enumerate(zip(self.models, self.datas, strict=True)):
            ctrl, site, constraint, push = self._io[i]
            ctrl[3:5] = velocity[i]
            for s in range(self.substeps):
                ctrl[0:2] = ramp[i, s]
                mujoco.mj_step(m, d)
            tcp[i] = site
            np.add(constraint, push, out=force[i])
        self._set_friction(range(self.n))
        self.setpoint = target
        self.executed = delta
        moved = (np.abs(self.tcp_true - self.tcp) > c.report_deadband).any(axis=1)
        if _count(moved):
            self.tcp[moved] = self.tcp_true[moved]
        self._update_progress()

    def _measure(self, i: int) -> None:
        _, site, constraint, push = self._io[i]
        self.tcp_true[i] = site
        # slide joints along x, y, z: the world axes; plus any push from outside (a collision
        # with the worker, a test's spike), as the arm's joint-torque sensors would feel it
        np.add(constraint, push, out=self.force[i])

    def _set_friction(self, rows) -> None:
        """The peg's Coulomb friction for the next tick: mu times the normal force of the
        slot on the peg, its floor (z) and walls (x), at the end of this one."""
        normal = self.friction * (np.abs(self.force[:, 0]) + np.abs(self.force[:, 2]))
        for i in rows:
            self._frictionloss[i][self._y_dof] = normal[i]

    # ---------------------------------------------------------------------------- measurements
    def _update_progress(self) -> None:
        """Extraction progress 0..1: the peg's displacement along the slot over 0.1 m."""
        np.minimum(
            np.abs(self.tcp_true[:, 1] - scene.BASE_CENTRE[1]) / scene.EXTRACTION,
            1.0,
            out=self.progress,
        )

    def place_worker(self, position: np.ndarray, yaw: np.ndarray) -> None:
        """Move the worker's body in the viewer (it has no physics)."""
        for i, d in enumerate(self.datas):
            d.mocap_pos[self._worker, :2] = position[i]
            d.mocap_quat[self._worker] = (np.cos(yaw[i] / 2), 0.0, 0.0, np.sin(yaw[i] / 2))
