"""The controller's end of the link, and the simulation's physics behind it.

`RobotLink` sends Cartesian setpoints and waits for the robot's STATE frames over any
python-can bus (`virtual` by default, `socketcan` or any other interface by configuration).
`LinkedPhysics` puts the link where the simulation's physics was (`HriTask(physics=...)`), so
the same Gymnasium environment, policy and supervisor drive a robot through the link: the
deployment path of the paper (policy -> link -> robot, state -> supervisor).
"""

from __future__ import annotations

import time

import can
import numpy as np

from cep_supervisor.adapters.sim import scene
from cep_supervisor.adapters.sim.physics import (
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    PhysicsConfig,
    moved_setpoint,
)

from . import frames as F


class LinkError(RuntimeError):
    """The robot did not answer as it must: a stale state, a refusal, a safety stop."""


def open_bus(interface: str = "virtual", channel: str = "cep-iiwa", **kw) -> can.BusABC:
    """A CAN FD bus; `virtual` needs no hardware (two buses on one channel see each other)."""
    return can.Bus(interface=interface, channel=channel, fd=True, **kw)


class RobotLink:
    def __init__(self, bus: can.BusABC, timeout: float = 0.05):
        self.bus = bus
        self.timeout = timeout
        self.seq = 0
        self.last_state: F.State | None = None
        self.refusals: list[F.Refused] = []
        self.counters = {
            "sent": 0, "states": 0, "stale": 0, "refused": 0, "malformed": 0, "bus_errors": 0
        }  # fmt: skip

    def _send(self, frame) -> None:
        try:
            self.bus.send(F.encode(frame), timeout=self.timeout)
            self.counters["sent"] += 1
        except can.CanError as exc:
            self.counters["bus_errors"] += 1
            raise LinkError(f"cannot send {type(frame).__name__}: {exc}") from exc

    def send_setpoint(self, position) -> int:
        self.seq = (self.seq + 1) & 0xFFFF
        self._send(F.Setpoint(self.seq, tuple(float(v) for v in position)))
        return self.seq

    def reset_safety(self) -> int:
        """Send RESET with a sequence number of its own, which the robot's next STATE echoes:
        the seq to wait for (`wait_state(acknowledging=...)`)."""
        self.seq = (self.seq + 1) & 0xFFFF
        self._send(F.Reset(self.seq))
        return self.seq

    def heartbeat(self, counter: int) -> None:
        self._send(F.Heartbeat(counter, from_robot=False))

    def wait_state(
        self, after_tick: int = -1, timeout: float | None = None, acknowledging: int | None = None
    ) -> F.State:
        """The first STATE frame newer than `after_tick` (and, with `acknowledging`, one that
        echoes that seq: the first state after a RESET); refusals are kept in `refusals`, the
        states skipped counted (`stale`). Raises LinkError when none arrives in time."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkError(
                    f"no state from the robot within {self.timeout if timeout is None else timeout}"
                    f" s (last tick {after_tick}): the link or the robot is down"
                )
            msg = self.bus.recv(timeout=left)
            if msg is None:
                continue
            try:
                frame = F.decode(msg)
            except F.FrameError:
                self.counters["malformed"] += 1
                continue
            if isinstance(frame, F.Refused):
                self.counters["refused"] += 1
                self.refusals.append(frame)
            elif isinstance(frame, F.State):
                if frame.tick <= after_tick or (
                    acknowledging is not None and frame.seq != acknowledging
                ):
                    self.counters["stale"] += 1
                    continue
                self.counters["states"] += 1
                self.last_state = frame
                return frame


# the workspace a hair inside its edges: a setpoint travels as f32, and 0.35 or 0.4 rounded to
# f32 falls outside the robot's bounds (a refusal)
_INSIDE_LOW, _INSIDE_HIGH = WORKSPACE_LOW + 1e-6, WORKSPACE_HIGH - 1e-6


class LinkedPhysics:
    """The `Physics` interface of one environment (`adapters/sim/physics.py`), over the link.

    `step(action)` sends the setpoint moved by the action and takes the robot's next state.
    The setpoint moves as the simulation's controller moves it (`Physics.step`): at most
    `max_step` a tick per component, inside the workspace and within `max_lead` of the
    measured TCP, so that it never runs ahead of the robot into a refusal (a setpoint more than
    the robot's `max_jump` from its own). `pump` advances the robot when it runs in this
    process (the simulated robot stepped lock-step; None for a robot that runs on its own
    clock). A safety stop the robot reports is `stopped` until the next reset: the
    environment ends the episode there as a failure (adapters/sim/env.py)."""

    def __init__(self, link: RobotLink, reset_robot=None, pump=None, owns=(), config=None):
        self.link = link
        self.config = config or PhysicsConfig()
        self._owns = list(owns)  # buses to shut down with it
        self.reset_robot = reset_robot  # friction -> None: put a new part in (simulated robot)
        self.pump = pump
        self.n = 1
        self.reach = self.config.max_step  # what one tick moves the setpoint at most
        self.start = np.zeros((1, 3))
        self.tcp = np.zeros((1, 3))
        self.tcp_true = self.tcp
        self.force = np.zeros((1, 3))
        self.friction = np.zeros(1)
        self.setpoint = np.zeros((1, 2))  # relative to the start
        self.executed = np.zeros((1, 2))
        self.progress = np.zeros(1)
        self.stopped = np.zeros(1, dtype=bool)  # the robot's safety stopped it (until a reset)
        self.state: F.State | None = None

    def reset(self, rows, friction: np.ndarray) -> None:
        self.friction[:] = np.atleast_1d(friction)[0]
        if self.reset_robot is not None:
            self.reset_robot(float(self.friction[0]))
        # the first state that answers this RESET: a robot on its own clock has sent states
        # of the last part meanwhile, which are stale (and a new part starts its ticks again)
        seq = self.link.reset_safety()
        self.state = None
        state = self._next_state(acknowledging=seq)
        self.start[0] = state.tcp
        self.setpoint[:] = 0.0
        self.executed[:] = 0.0
        self._take(state)

    def step(self, action: np.ndarray) -> None:
        start = self.start[:, :2]
        action = np.asarray(action, dtype=np.float64).reshape(1, 2)
        moved = moved_setpoint(self.setpoint, action, self.tcp[:, :2] - start,
                               _INSIDE_LOW - start, _INSIDE_HIGH - start, self.config)  # fmt: skip
        self.executed[:] = moved - self.setpoint
        self.setpoint[:] = moved
        self.link.send_setpoint(self.start[0] + np.array([*moved[0], 0.0]))
        self._take(self._next_state())

    def _next_state(self, acknowledging: int | None = None) -> F.State:
        after = -1 if self.state is None else self.state.tick
        if self.pump is not None:
            self.pump()
        self.state = self.link.wait_state(after, acknowledging=acknowledging)
        return self.state

    def _take(self, state: F.State) -> None:
        self.stopped[0] = state.status == F.STOPPED
        self.tcp[0] = state.tcp
        self.force[0] = state.force
        self.progress[0] = min(abs(state.tcp[1] - scene.BASE_CENTRE[1]) / scene.EXTRACTION, 1.0)

    def place_worker(self, position, yaw) -> None:
        pass  # the real worker needs no placing

    def close(self) -> None:
        for bus in self._owns:
            bus.shutdown()
        self._owns.clear()
