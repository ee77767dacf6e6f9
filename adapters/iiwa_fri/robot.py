"""The robot end of the link: what a compliance controller on the LBR iiwa does with the frames,
simulated on the MuJoCo physics of `adapters/sim` (its TCP and contact forces).

Each control period (`step`, or `run` in real time) it
1. reads every frame waiting on the bus: the latest SETPOINT wins, a RESET clears a latched
   safety stop (and its seq is echoed in the next STATE, so the controller knows which state
   answers it); malformed frames are counted and dropped;
2. refuses a setpoint outside the workspace or more than `max_jump` from the current setpoint
   (a REFUSED frame with the reason), or any setpoint while stopped;
3. holds position when no setpoint arrived for `watchdog` periods (status HOLDING);
4. moves one tick on the physics (the compliant controller: deadband, speed limit);
5. stops and latches (status STOPPED, safety FORCE) in the same period when the external force
   (the measured force minus the one at the grasp, taken at reset) exceeds `force_limit`: the
   setpoint becomes where the TCP is, and stays so until a RESET;
6. sends a STATE frame, with the contact force as the simulation measures it (its 2 N preload
   in the slot included), so that an agent sees the same observation over the link as in the
   simulation; the tare is the stop's business only.

`step` and `reset` take a lock: a robot that `run`s on its own clock in a thread can be given
a new part from the controller's thread.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import can
import numpy as np

from cep_supervisor.adapters.sim.physics import (
    CONTROL_DT,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    Physics,
    PhysicsConfig,
)

from . import frames as F


@dataclass(frozen=True)
class SafetyConfig:
    force_limit: float = 3.0  # N: the paper's F_max
    watchdog: int = 3  # control periods without a setpoint before holding position
    max_jump: float = 0.05  # m: a setpoint this far from the current one is a fault


class SimulatedRobot:
    def __init__(
        self,
        bus: can.BusABC,
        physics: Physics | None = None,
        safety: SafetyConfig | None = None,
    ):
        self.bus = bus
        self.physics = physics or Physics(1, PhysicsConfig())
        self.safety = safety or SafetyConfig()
        self.tick = 0
        self.seq = 0  # the last setpoint applied
        self.status = F.FOLLOWING
        self.safety_state = F.SAFETY_OK
        self.silent = 0  # periods since the last setpoint
        self.tare = np.zeros(3)
        self.counters = {"setpoints": 0, "refused": 0, "malformed": 0, "stops": 0, "resets": 0}
        self._target: np.ndarray | None = None  # the setpoint to reach, robot frame (x, y)
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def reset(self, friction: float = 0.05) -> None:
        """A new part: the peg in the middle of the slot, at rest; the force sensor tared."""
        with self._lock:
            self._reset(friction)

    def _reset(self, friction: float) -> None:
        self.physics.reset([0], np.array([friction]))
        self.tare = self.physics.force[0].copy()
        self.tick = 0
        self.silent = 0
        self.status, self.safety_state = F.FOLLOWING, F.SAFETY_OK
        self._target = self.physics.start[0, :2].copy()

    @property
    def external_force(self) -> np.ndarray:
        """The force the stop watches: the measured one minus the one at the grasp."""
        return self.physics.force[0] - self.tare

    # ------------------------------------------------------------------------------- period
    def step(self) -> F.State:
        with self._lock:
            return self._step()

    def _step(self) -> F.State:
        if self._target is None:
            self._reset(0.05)
        self.silent += 1
        self._read_frames()  # a setpoint sets `silent` back to 0
        p = self.physics
        if self.status == F.STOPPED:
            delta = np.zeros(2)
        else:
            if self.silent > self.safety.watchdog:
                self.status = F.HOLDING
                self._target = p.start[0, :2] + p.setpoint[0]  # stay where the setpoint is
            delta = self._target - (p.start[0, :2] + p.setpoint[0])
        p.step(delta[None])
        self.tick += 1
        if np.linalg.norm(self.external_force) > self.safety.force_limit and (
            self.status != F.STOPPED
        ):
            self._safety_stop()
        state = F.State(
            self.seq,
            self.tick,
            tuple(float(v) for v in p.tcp[0]),
            tuple(float(v) for v in p.force[0]),
            self.status,
            self.safety_state,
        )
        self._send(state)
        return state

    def _safety_stop(self) -> None:
        p = self.physics
        self.status, self.safety_state = F.STOPPED, F.SAFETY_FORCE
        p.setpoint[0] = p.tcp_true[0, :2] - p.start[0, :2]  # stop where it is
        self._target = p.tcp_true[0, :2].copy()
        self.counters["stops"] += 1

    def _read_frames(self) -> None:
        while True:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return
            try:
                frame = F.decode(msg)
            except F.FrameError:
                self.counters["malformed"] += 1
                continue
            if isinstance(frame, F.Setpoint):
                self._setpoint(frame)
            elif isinstance(frame, F.Reset):
                self._reset_safety(frame)
            elif isinstance(frame, F.Heartbeat) and not frame.from_robot:
                self._send(F.Heartbeat(frame.counter, from_robot=True))

    def _setpoint(self, frame: F.Setpoint) -> None:
        target = np.array(frame.position[:2])
        current = self.physics.start[0, :2] + self.physics.setpoint[0]
        reason = None
        if self.status == F.STOPPED:
            reason = F.STOPPED_REFUSAL
        elif np.any(target < WORKSPACE_LOW) or np.any(target > WORKSPACE_HIGH):
            reason = F.OUTSIDE_WORKSPACE
        elif np.linalg.norm(target - current) > self.safety.max_jump:
            reason = F.STEP_TOO_LARGE
        if reason is not None:
            self.counters["refused"] += 1
            self._send(F.Refused(frame.seq, reason))
            return
        self.counters["setpoints"] += 1
        self._target = target
        self.seq = frame.seq
        self.silent = 0
        self.status = F.FOLLOWING

    def _reset_safety(self, frame: F.Reset) -> None:
        self.seq = frame.seq  # the next STATE answers this RESET
        if self.status == F.STOPPED:
            self.counters["resets"] += 1
            self.status, self.safety_state = F.HOLDING, F.SAFETY_OK
            self.silent = self.safety.watchdog + 1  # hold until a setpoint comes

    def _send(self, frame) -> None:
        try:
            self.bus.send(F.encode(frame))
        except can.CanError:
            pass  # the controller sees a missing state and says so

    # ------------------------------------------------------------------------------ real time
    def run(self, period: float = CONTROL_DT) -> None:
        """Step at `period` until `stop()`."""
        self._stop.clear()
        next_time = time.monotonic()
        while not self._stop.is_set():
            self.step()
            next_time += period
            time.sleep(max(0.0, next_time - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()


def simulated_link(interface: str = "virtual", channel: str = "cep-iiwa"):
    """The simulated LBR iiwa on one end of a CAN bus and the simulation's physics on the
    other (the deployment path: policy -> link -> robot), stepped lock-step."""
    from .link import LinkedPhysics, RobotLink, open_bus

    robot_bus, controller_bus = open_bus(interface, channel), open_bus(interface, channel)
    robot = SimulatedRobot(robot_bus)
    return LinkedPhysics(
        RobotLink(controller_bus), reset_robot=robot.reset, pump=robot.step,
        owns=(robot_bus, controller_bus), config=robot.physics.config,  # the same limits
    )  # fmt: skip
