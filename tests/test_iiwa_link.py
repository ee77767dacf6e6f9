"""The compliance link to the LBR iiwa: frames, the robot's safety behaviour, faults
on the bus, and the deployment path, on python-can's virtual interface."""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cep_supervisor.adapters.iiwa_fri import frames as F
from cep_supervisor.adapters.iiwa_fri.link import LinkedPhysics, LinkError, RobotLink, open_bus
from cep_supervisor.adapters.iiwa_fri.robot import SafetyConfig, SimulatedRobot
from cep_supervisor.adapters.sim.agent import SAFETY_STOP, run_episodes
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import HriDisassemblyEnv, HriDisassemblyVectorEnv, stop_penalty

_channels = itertools.count()


@pytest.fixture
def buses():
    """A robot bus and a controller bus on a fresh virtual channel."""
    name = f"test-{next(_channels)}"
    robot_bus, controller_bus = open_bus(channel=name), open_bus(channel=name)
    yield robot_bus, controller_bus
    robot_bus.shutdown()
    controller_bus.shutdown()


# ----------------------------------------------------------------------------------- codec
FRAMES = [
    F.Setpoint(7, (0.65, -0.02, 0.04)),
    F.Reset(3),
    F.Heartbeat(123456, from_robot=False),
    F.Heartbeat(9, from_robot=True),
    F.State(7, 42, (0.65, 0.01, 0.04), (0.1, -0.2, 1.5), F.HOLDING, F.SAFETY_OK),
    F.State(8, 43, (0.6, 0.0, 0.04), (3.5, 0.0, 0.0), F.STOPPED, F.SAFETY_FORCE),
    F.Refused(9, F.STEP_TOO_LARGE),
]


@pytest.mark.parametrize("frame", FRAMES, ids=lambda f: type(f).__name__)
def test_every_frame_round_trips(frame):
    msg = F.encode(frame)
    assert msg.is_fd and not msg.is_extended_id and len(msg.data) <= 64
    back = F.decode(msg)
    assert type(back) is type(frame)
    for name in frame.__dataclass_fields__:
        np.testing.assert_allclose(getattr(back, name), getattr(frame, name), rtol=1e-6)


@pytest.mark.parametrize("frame", FRAMES, ids=lambda f: type(f).__name__)
def test_every_frame_has_a_can_fd_length_and_survives_socketcan_framing(frame):
    """CAN FD carries only some lengths; SocketCAN pads any other (15 bytes to 16, 33 to 48),
    so a frame must be sent at one and read back padded. python-can's own SocketCAN frame
    code runs here without a device."""
    from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame

    msg = F.encode(frame)
    assert len(msg.data) in can.util.CAN_FD_DLC
    _, _, _, data = dissect_can_frame(build_can_frame(msg))
    assert type(F.decode(_raw(msg.arbitration_id, data))) is type(frame)


@given(
    seq=st.integers(0, 0xFFFF),
    xyz=st.tuples(*[st.floats(-2, 2, width=32)] * 3),
)
@settings(max_examples=200, deadline=None)
def test_setpoints_round_trip_for_any_value(seq, xyz):
    back = F.decode(F.encode(F.Setpoint(seq, xyz)))
    assert back.seq == seq and back.position == xyz


def _raw(ident, data, extended=False):
    return can.Message(arbitration_id=ident, data=data, is_fd=True, is_extended_id=extended)


@pytest.mark.parametrize(
    "msg, message",
    [
        (_raw(0x123, bytes(15)), "unknown frame id 0x123"),
        (_raw(F.SETPOINT_ID, bytes(15), extended=True), "unknown frame id"),
        (_raw(F.SETPOINT_ID, bytes(14)), "14 bytes, expected 15"),
        (_raw(F.SETPOINT_ID, bytes([2]) + bytes(14)), "version 2, expected 1"),
        (_raw(F.SETPOINT_ID, F.encode(F.Setpoint(1, (np.nan, 0, 0))).data), "not finite"),
        (_raw(F.RESET_ID, bytes([1]) + bytes(6)), "without its magic"),
        (_raw(F.STATE_ID, bytes(F.encode(FRAMES[4]).data[:31]) + bytes([9, 0])), "status 9"),
        (_raw(F.REFUSED_ID, bytes([1, 0, 0, 7])), "reason 7"),
    ],
)
def test_malformed_frames_are_rejected_with_what_is_wrong(msg, message):
    with pytest.raises(F.FrameError, match=message):
        F.decode(msg)


# ---------------------------------------------------------------------------- the robot end
def robot_and_link(buses, **safety):
    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus, safety=SafetyConfig(**safety))
    robot.reset(friction=0.05)
    return robot, RobotLink(controller_bus)


def move(robot, link, target):
    link.send_setpoint(target)
    robot.step()
    return link.wait_state()


def test_setpoints_move_the_robot_and_states_come_back(buses):
    robot, link = robot_and_link(buses)
    start = np.array(robot.physics.start[0])
    for k in range(1, 21):
        state = move(robot, link, start + [0.0, 0.002 * k, 0.0])
    assert state.status == F.FOLLOWING and state.safety == F.SAFETY_OK
    assert state.seq == link.seq and state.tick == 20
    assert state.tcp[1] - start[1] == pytest.approx(0.04, abs=0.003)
    # the stop's force is tared at the grasp: sliding friction only; the state reports the
    # contact force as the simulation measures it (the 2 N preload in the slot included)
    assert np.linalg.norm(robot.external_force) < 1.0
    np.testing.assert_allclose(state.force, robot.physics.force[0], rtol=1e-6, atol=1e-6)
    assert state.force[2] > 1.5


@given(spike_at=st.integers(1, 30), size=st.floats(3.5, 40.0))
@settings(max_examples=25, deadline=None)
def test_a_force_spike_always_stops_the_robot_within_one_control_period(spike_at, size):
    name = f"spike-{next(_channels)}"
    with open_bus(channel=name) as robot_bus, open_bus(channel=name) as controller_bus:
        robot = SimulatedRobot(robot_bus)
        robot.reset(friction=0.05)
        link = RobotLink(controller_bus)
        start = np.array(robot.physics.start[0])
        body = robot.physics.models[0].body("tcp").id
        for k in range(1, 40):
            data = robot.physics.datas[0]
            data.xfrc_applied[body, :3] = [0.0, size, 0.0] if k == spike_at else 0.0
            state = move(robot, link, start + [0.0, 0.002 * k, 0.0])
            if k < spike_at:
                assert state.status == F.FOLLOWING
            elif k == spike_at:  # the period of the spike reports the stop
                assert state.status == F.STOPPED and state.safety == F.SAFETY_FORCE
                stopped_at = np.array(state.tcp)
            else:  # latched: setpoints are refused, the robot brakes and stays
                assert state.status == F.STOPPED
                braking = np.linalg.norm(np.array(state.tcp[:2]) - stopped_at[:2])
                assert braking < 5e-3  # the spike's momentum, damped; it follows no setpoint
        assert link.refusals and all(r.reason == F.STOPPED_REFUSAL for r in link.refusals)
        assert state.tcp[1] - start[1] < 0.002 * spike_at + 5e-3  # it stopped where it was hit


def test_the_stop_latches_until_an_explicit_reset(buses):
    robot, link = robot_and_link(buses, force_limit=3.0)
    start = np.array(robot.physics.start[0])
    for k in range(1, 15):  # push into the slot's wall: the contact force rises past 3 N
        state = move(robot, link, start + [0.0025 * k, 0.0, 0.0])
        if state.status == F.STOPPED:
            break
    assert state.status == F.STOPPED and robot.counters["stops"] == 1
    for _ in range(5):
        state = move(robot, link, start)
        assert state.status == F.STOPPED
    link.reset_safety()
    robot.step()
    state = link.wait_state()
    assert state.status == F.HOLDING and state.safety == F.SAFETY_OK
    state = move(robot, link, start)
    assert state.status == F.FOLLOWING


def test_the_watchdog_holds_position_when_setpoints_stop(buses):
    robot, link = robot_and_link(buses, watchdog=3)
    start = np.array(robot.physics.start[0])
    for k in range(1, 11):
        move(robot, link, start + [0.0, 0.0025 * k, 0.0])
    held = []
    for _ in range(30):  # no more setpoints
        robot.step()
        held.append(link.wait_state())
    assert [s.status for s in held[:3]] == [F.FOLLOWING] * 3
    assert all(s.status == F.HOLDING for s in held[3:])
    ys = np.array([s.tcp[1] for s in held[10:]])
    assert np.ptp(ys) == 0.0  # it holds: exactly still once settled
    state = move(robot, link, np.array(held[-1].tcp) + [0.0, 0.001, 0.0])
    assert state.status == F.FOLLOWING  # setpoints again: it follows again


@pytest.mark.parametrize(
    "offset, reason",
    [([0.5, 0.0, 0.0], F.OUTSIDE_WORKSPACE), ([0.0, 0.06, 0.0], F.STEP_TOO_LARGE)],
)
def test_unsafe_setpoints_are_refused_with_a_reason(buses, offset, reason):
    robot, link = robot_and_link(buses)
    start = np.array(robot.physics.start[0])
    before = move(robot, link, start)
    seq = link.send_setpoint(start + offset)
    robot.step()
    state = link.wait_state()
    assert link.refusals[-1] == F.Refused(seq, reason)
    assert state.seq == before.seq  # the refused setpoint was not applied
    np.testing.assert_allclose(state.tcp, before.tcp, atol=1e-4)


# --------------------------------------------------------------------------- faults on the bus
class LossyBus(can.BusABC):
    """A virtual bus that loses the frames sent on the ticks listed (or fails sending)."""

    def __init__(self, channel, lose=(), fail=False):
        self._inner = open_bus(channel=channel)
        self.lose, self.fail, self.sent = set(lose), fail, 0
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        self.sent += 1
        if self.fail:
            raise can.CanOperationError("bus off")
        if self.sent not in self.lose:
            self._inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self._inner.recv(timeout), False

    def shutdown(self):
        self._inner.shutdown()
        super().shutdown()


def test_lost_state_frames_are_a_clear_stale_state_error():
    name = f"lossy-{next(_channels)}"
    robot_bus = LossyBus(name, lose={3})  # the robot's third frame is lost
    controller_bus = open_bus(channel=name)
    try:
        robot = SimulatedRobot(robot_bus)
        robot.reset()
        link = RobotLink(controller_bus, timeout=0.05)
        start = np.array(robot.physics.start[0])
        move(robot, link, start)
        move(robot, link, start)
        link.send_setpoint(start)
        robot.step()
        with pytest.raises(LinkError, match="no state from the robot within 0.05 s"):
            link.wait_state(after_tick=2)
        state = move(robot, link, start)  # the next period's state comes through again
        assert state.tick == 4
    finally:
        robot_bus.shutdown()
        controller_bus.shutdown()


def test_a_bus_error_on_send_is_counted_and_raised_clearly():
    name = f"off-{next(_channels)}"
    bus = LossyBus(name, fail=True)
    try:
        link = RobotLink(bus)
        with pytest.raises(LinkError, match="cannot send Setpoint: bus off"):
            link.send_setpoint([0.65, 0.0, 0.04])
        assert link.counters["bus_errors"] == 1
    finally:
        bus.shutdown()


def test_malformed_frames_on_the_bus_are_counted_and_skipped(buses):
    robot, link = robot_and_link(buses)
    robot_bus, controller_bus = buses
    controller_bus.send(_raw(F.SETPOINT_ID, bytes(3)))  # garbage to the robot
    robot_bus.send(_raw(0x7FF, bytes(8)))  # and to the controller
    state = move(robot, link, np.array(robot.physics.start[0]))
    assert robot.counters["malformed"] == 1 and link.counters["malformed"] == 1
    assert state.status == F.FOLLOWING


def test_heartbeats_are_answered(buses):
    robot, link = robot_and_link(buses)
    link.heartbeat(77)
    robot.step()
    robot_bus, controller_bus = buses
    seen = [F.decode(m) for m in iter(lambda: controller_bus.recv(0.01), None)]
    assert F.Heartbeat(77, from_robot=True) in seen


# ------------------------------------------------------------------------- deployment path
def test_the_policy_drives_the_robot_through_the_link_with_the_supervisor_watching(buses):
    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus)
    link = RobotLink(controller_bus)
    env = HriDisassemblyEnv(physics=LinkedPhysics(link, reset_robot=robot.reset, pump=robot.step))
    for scenario in ("cooperative-right", "collaborative-left"):
        obs, _ = env.reset(seed=3, options={"scenario": scenario})
        expert = ScriptedExpert(env.task.physics.start[0])
        while True:
            obs, _, terminated, truncated, info = env.step(expert(obs)[0])
            if terminated or truncated:
                break
        assert info["verdict"] == "success", scenario
    assert robot.counters["stops"] == 0 and robot.counters["refused"] == 0
    # every frame sent (a reset per episode, then the setpoints) was answered by a state
    assert link.counters["states"] == link.counters["sent"]
    # this side moves the setpoint as the simulation's controller does: the same reach
    np.testing.assert_allclose(env.action_reach, HriDisassemblyEnv().action_reach)


def linked_episode(buses):
    """(robot, link, physics, env): the simulated robot and the environment over the link,
    a cooperative-right episode begun."""
    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus)
    link = RobotLink(controller_bus)
    physics = LinkedPhysics(link, reset_robot=robot.reset, pump=robot.step)
    env = HriDisassemblyEnv(physics=physics)
    env.reset(seed=1, options={"scenario": "cooperative-right"})
    return robot, link, physics, env


def test_the_setpoint_does_not_run_ahead_of_the_robot(buses):
    """Full-scale actions (0.02 m a tick, eight times what the robot moves): the setpoint
    moves as the simulation's controller moves it, so the robot refuses none of them and
    follows. Before, the setpoint ran 2 cm a tick ahead, and from the third tick on every
    setpoint was refused as a jump, the robot holding where it was."""
    robot, link, physics, env = linked_episode(buses)
    start = physics.tcp[0, 1]
    for _ in range(40):
        env.step(np.array([0.0, 0.02], dtype=np.float32))  # out along the slot, full scale
        lead = physics.setpoint[0] - (physics.tcp[0, :2] - physics.start[0, :2])
        assert np.all(np.abs(lead) <= physics.config.controller.max_lead + 1e-9)
    assert robot.counters["refused"] == 0 and link.counters["refused"] == 0
    assert physics.tcp[0, 1] > start + 0.05  # it followed: 40 ticks of up to 2.5 mm
    assert np.abs(physics.executed[0]).max() <= physics.config.max_step + 1e-12


def test_the_bridge_publishes_its_samples_to_the_daemon_which_records_them(tmp_path):
    import subprocess
    import sys

    from zenoh_helpers import daemon

    from cep_supervisor.service.recording import decoded

    record = tmp_path / "deploy.mcap"
    with daemon(record=record) as (_, port):
        out = subprocess.run(
            [sys.executable, "-m", "cep_supervisor.cli", "sim", "--link", "--envs", "1",
             "--episodes", "2", "--scenario", "collaborative-right", "--supervisor", "zenoh",
             "--connect", f"tcp/127.0.0.1:{port}", "--can-channel", "bridge-test", "-q"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "success rate: 100.0%" in out.stdout
    feedback = [fb for _, fb in decoded(record, "feedback")]
    assert sum(fb["terminate"] == "success" for fb in feedback) == 2
    assert len([s for _, s in decoded(record, "evaluate")]) == len(feedback)


def test_a_setpoint_at_the_workspace_edge_is_not_refused(buses):
    """The setpoint is clamped a hair inside the workspace: it travels as f32, and the edges
    0.35 and +-0.4 rounded to f32 fall outside the robot's bounds (every setpoint at the edge
    was refused)."""
    robot, link, physics, env = linked_episode(buses)
    for _ in range(220):  # out along the slot to the workspace's edge at y = -0.4, and on
        env.step(np.array([0.0, -0.02], dtype=np.float32))
    assert robot.counters["refused"] == 0
    assert physics.tcp[0, 1] < -0.39


# ------------------------------------------------------------------ a safety stop is a failure
def test_a_safety_stop_ends_the_episode_as_a_failure_with_the_worst_failure_penalty(buses):
    """Pushing into the slot's wall at full scale trips the 3 N stop: the episode terminates
    there (not truncated, not run on to the supervisor's On time) as a failure, with the
    model's most negative failure penalty as the tick's reward, and the next reset clears
    the stop. Before, the episode ran on frozen, without a verdict."""
    robot, link, physics, env = linked_episode(buses)
    ticks, terminated, truncated = 0, False, False
    while not (terminated or truncated) and ticks < 200:
        _, reward, terminated, truncated, info = env.step(np.array([0.02, 0.0], dtype=np.float32))
        ticks += 1
    assert terminated and not truncated and ticks < 50
    assert info["verdict"] == "failure" and info["safety_stop"]
    assert robot.counters["stops"] == 1 and physics.stopped[0]
    worst = stop_penalty(env.core.model)
    assert worst == -50.0 and reward <= worst
    _, info = env.reset(seed=2)
    assert not physics.stopped[0] and not info["safety_stop"] and robot.status != F.STOPPED
    _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert not terminated and not info["safety_stop"] and reward > worst


def test_every_success_rate_counts_a_stop_as_a_failure(buses):
    """run_episodes (`cep-supervisor sim`, the policies' evaluation) and the vector
    environment's final_info (the training loop's success counter) over the link."""
    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus)
    physics = LinkedPhysics(RobotLink(controller_bus), reset_robot=robot.reset, pump=robot.step)
    env = HriDisassemblyVectorEnv(1, physics=physics, scenario="cooperative-right")
    finals = []
    original = env.step

    def step(actions):
        out = original(actions)
        if out[2].any() or out[3].any():
            finals.append(out[4]["final_info"])
        return out

    env.step = step
    push = lambda obs: np.tile(np.array([0.02, 0.0], dtype=np.float32), (len(obs), 1))  # noqa: E731
    summary = run_episodes(env, push, 2, seed=4)
    assert [e.verdict for e in summary.episodes] == ["failure", "failure"]
    assert all(SAFETY_STOP in e.ended_by for e in summary.episodes)
    assert all(e.length < 50 for e in summary.episodes)  # ended by the stop, not by On time
    assert summary.rate() == 0.0 and summary.rate("failure") == 1.0
    assert all(f["failure"][0] and not f["success"][0] and f["safety_stop"][0] for f in finals)
    assert robot.counters["stops"] == 2


def test_table3_counts_a_stop_as_a_failure():
    """With a force limit below the 2 N preload released when the peg leaves the slot, every
    cooperative attempt stops: Table 3 counts each as a failure and a safety stop."""
    from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig
    from cep_supervisor.adapters.iiwa_fri.table3 import attempt_all

    scenario = dict(side="right", mode="cooperative", switch_side=False, switch_mode=False)
    out = attempt_all(1e-3, scenario, 2, 0, FaultConfig(), safety=SafetyConfig(force_limit=1.0))
    assert out["success"] == 0 and out["failure"] == 2 and out["safety stops"] == 2


def test_the_stop_penalty_is_the_models_most_negative_failure_penalty():
    from cep_supervisor.lang import compile_model, resolve_model_path

    text = resolve_model_path("hri_disassembly").read_text(encoding="utf-8")
    assert stop_penalty(compile_model(text)) == -50.0
    # a failure condition worse than the others, and a non-failing penalty worse still
    text = text.replace(
        'name = "Incorrect disassembly"\n  constraint = "r.Displacement < 0.1"\n  penalty = -50',
        'name = "Incorrect disassembly"\n  constraint = "r.Displacement < 0.1"\n  penalty = -80',
        1,
    ).replace("penalty = -2", "penalty = -100", 1)
    assert stop_penalty(compile_model(text)) == -80.0


# ----------------------------------------------------------------------- the state after RESET
def test_the_state_after_a_reset_answers_the_reset_not_a_stale_frame(buses):
    """A robot on its own clock goes on sending states between episodes; the first state
    taken after a reset must be one that answers the RESET (it echoes its seq), with the new
    part's TCP, not a stale one of the last part. Before, the first state of any tick was
    taken: a stale one made the episode's start the last part's end."""
    robot, link, physics, env = linked_episode(buses)
    for _ in range(80):  # out along the slot
        env.step(np.array([0.0, 0.02], dtype=np.float32))
    for _ in range(5):  # the robot's own clock: states the controller has not read
        robot.step()
    out_there = np.array(robot.physics.tcp[0])
    env.reset(seed=3, options={"scenario": "cooperative-left"})
    assert link.counters["stale"] == 5
    np.testing.assert_allclose(physics.start[0], robot.physics.start[0], atol=1e-6)
    assert abs(physics.start[0, 1] - out_there[1]) > 0.05
    assert physics.state.seq == link.seq and physics.state.tick == 1


def test_a_robot_on_its_own_clock_starts_each_episode_at_its_new_part(buses):
    """The simulated robot run in real time in a thread (`run`), the controller unpumped."""
    import threading

    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus)
    robot.reset()
    link = RobotLink(controller_bus, timeout=5.0)  # no timing asserted: generous
    physics = LinkedPhysics(link, reset_robot=robot.reset, pump=None)
    env = HriDisassemblyEnv(physics=physics)
    clock = threading.Thread(target=robot.run, daemon=True)
    clock.start()
    try:
        for seed in range(2):
            env.reset(seed=seed, options={"scenario": "cooperative-right"})
            np.testing.assert_allclose(physics.start[0], robot.physics.start[0], atol=1e-6)
            assert physics.state.seq == link.seq
            for _ in range(60):
                env.step(np.array([0.0, 0.02], dtype=np.float32))
            assert physics.tcp[0, 1] > physics.start[0, 1] + 0.02  # it followed
    finally:
        robot.stop()
        clock.join(timeout=5)


# ------------------------------------------------------------- the same observation on both ends
def test_the_agent_sees_the_same_observation_over_the_link_as_in_the_simulation(buses):
    """The same seed and actions: every observation over the link is the simulation's, to
    f32 (the frames' precision), the 2 N preload in the slot included. Before, the link's
    force was tared at the grasp: 2 N less in z than what the policies were trained on."""
    robot_bus, controller_bus = buses
    robot = SimulatedRobot(robot_bus)
    physics = LinkedPhysics(RobotLink(controller_bus), reset_robot=robot.reset, pump=robot.step)
    linked, simulated = HriDisassemblyEnv(physics=physics), HriDisassemblyEnv()
    for scenario in ("cooperative-right", "collaborative-left"):
        a, _ = linked.reset(seed=3, options={"scenario": scenario})
        b, _ = simulated.reset(seed=3, options={"scenario": scenario})
        expert = ScriptedExpert(linked.task.physics.start[0])
        in_slot = 0
        for _ in range(400):
            action = expert(a)[0]
            a, ra, ta, tra, ia = linked.step(action)
            b, rb, tb, trb, ib = simulated.step(action)
            np.testing.assert_allclose(a, b, atol=1e-5)
            assert ra == rb and ia["verdict"] == ib["verdict"]
            in_slot += a[8] > 1.5  # the preload, seen on both ends
            if ta or tra:
                break
        assert ta and ia["verdict"] == "success" and in_slot > 10
