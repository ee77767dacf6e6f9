"""The skeleton-tracking feed: each fault, the recorded format, the relay over Zenoh,
and what the supervisor makes of lost tracking."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from zenoh_helpers import free_port

from cep_supervisor.adapters.camera_skeleton.feed import CameraSkeleton, FaultConfig, robot_links
from cep_supervisor.adapters.camera_skeleton.recorded import (
    RecordedFeed,
    RecordedSource,
    RecordingError,
    read_keypoints,
    write_keypoints,
)
from cep_supervisor.adapters.camera_skeleton.relay import ZenohSkeleton, frame_message
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import Supervised
from cep_supervisor.adapters.sim.task import TaskConfig
from cep_supervisor.service import protocol as P
from cep_supervisor.service.transport import ZenohOptions, make_config

DT = 0.01


def walking_truth(ticks: int, n: int = 1) -> np.ndarray:
    """(ticks, n, 17, 3): keypoints that move 1 cm per tick, so every frame is distinct."""
    base = np.linspace(0, 1, 17 * 3).reshape(17, 3)
    return np.array([[base + 0.01 * k + r for r in range(n)] for k in range(ticks)])


def run_feed(config: FaultConfig, truth: np.ndarray, seed=0, tcp=None) -> CameraSkeleton:
    """The tracker's faults alone (the self-filter has tests of its own)."""
    ticks, n = truth.shape[:2]
    feed = CameraSkeleton(n, config, DT, self_filter=None)
    feed.reset(np.arange(n), np.random.default_rng(seed))
    tcp = np.tile([0.65, 0.0, 0.04], (n, 1)) if tcp is None else tcp
    feed.outputs = []
    for k in range(ticks):
        out = feed.observe(truth[k], np.arange(n), np.full(n, k * DT), tcp)
        feed.outputs.append(out)
    feed.outputs = np.array(feed.outputs)
    return feed


def test_without_faults_the_feed_is_the_truth():
    truth = walking_truth(20, 2)
    out = run_feed(FaultConfig(noise=0.0), truth).outputs
    np.testing.assert_array_equal(out, truth)


def test_noise_is_bounded_per_axis_seeded_and_different_per_environment():
    truth = np.repeat(walking_truth(1, 3), 400, axis=0)
    a = run_feed(FaultConfig(noise=0.02), truth, seed=1).outputs
    b = run_feed(FaultConfig(noise=0.02), truth, seed=1).outputs
    c = run_feed(FaultConfig(noise=0.02), truth, seed=2).outputs
    err = a - truth
    assert np.abs(err).max() <= 0.02
    assert np.abs(err).max() > 0.019 and abs(err.mean()) < 1e-3  # uniform over the bound
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(err[:, 0], err[:, 1])


def test_a_slower_camera_holds_the_last_frame():
    truth = walking_truth(40)
    out = run_feed(FaultConfig(noise=0.0, camera_hz=25.0), truth).outputs
    for k in range(40):
        frame_tick = (k // 4) * 4  # 25 Hz against a 100 Hz control loop
        np.testing.assert_allclose(out[k], truth[frame_tick])


def test_latency_delivers_the_frame_of_k_frames_ago():
    truth = walking_truth(30)
    out = run_feed(FaultConfig(noise=0.0, latency=3), truth).outputs
    assert np.isnan(out[:3]).all()  # nothing yet
    np.testing.assert_allclose(out[3:], truth[:-3])
    # with a slower camera, latency counts camera frames
    out = run_feed(FaultConfig(noise=0.0, camera_hz=50.0, latency=2), truth).outputs
    np.testing.assert_allclose(out[4:6], truth[0:2][[0, 0]])
    np.testing.assert_allclose(out[6], truth[2])


def test_dropped_frames_lose_the_whole_skeleton():
    truth = np.repeat(walking_truth(1), 3000, axis=0)
    out = run_feed(FaultConfig(noise=0.0, drop=0.3), truth, seed=4).outputs[:, 0]
    lost = np.isnan(out).all(axis=(1, 2))
    partial = np.isnan(out).any(axis=(1, 2)) & ~lost
    assert 0.27 < lost.mean() < 0.33
    assert not partial.any()


def test_low_confidence_keypoints_are_not_tracked():
    truth = np.repeat(walking_truth(1), 2000, axis=0)
    feed = run_feed(FaultConfig(noise=0.0, low_confidence=0.2), truth, seed=5)
    lost = np.isnan(feed.outputs[:, 0]).any(axis=-1)  # (ticks, 17)
    assert 0.18 < lost.mean() < 0.22
    assert lost.any(axis=1).mean() > 0.9 and not lost.all(axis=1).any()  # single keypoints
    # the last frame: what is lost is what had a low confidence
    assert (feed.confidence[0][lost[-1]] < 0.5).all()
    assert (feed.confidence[0][~lost[-1]] >= 0.5).all()


def test_misidentified_keypoints_snap_onto_the_robot_for_a_while():
    ticks = 400
    truth = np.repeat(walking_truth(1), ticks, axis=0) + np.array([3.0, 3.0, 0.0])  # far away
    tcp = np.array([[0.65, -0.05, 0.04]])
    config = FaultConfig(noise=0.0, misidentify=0.05, misidentify_frames=(10, 20))
    feed = CameraSkeleton(1, config, DT, self_filter=None)  # what the tracker reports
    feed.reset([0], np.random.default_rng(6))
    links = robot_links(tcp, 8)[0]
    flags = []
    for k in range(ticks):
        out = feed.observe(truth[k], np.array([0]), np.array([k * DT]), tcp)[0]
        on_robot = np.min(np.linalg.norm(out[:, None] - links[None], axis=2), axis=1) < 1e-9
        np.testing.assert_array_equal(on_robot, feed.misidentified[0])
        assert feed.misidentified[0].sum() in (0, config.misidentify_points)
        flags.append(feed.misidentified[0].any())
    flags = np.array(flags, dtype=int)
    starts = np.flatnonzero(np.diff(flags) == 1)
    ends = np.flatnonzero(np.diff(flags) == -1)
    assert len(starts) >= 3
    for s, e in zip(starts, ends[ends > starts[0]], strict=False):
        assert 10 <= e - s <= 20  # each lasts misidentify_frames
    # the links run from the shoulder to the TCP
    np.testing.assert_allclose(links[-1], tcp[0])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(noise=-1), "noise"),
        (dict(drop=1.5), "drop"),
        (dict(latency=-1), "latency"),
        (dict(camera_hz=0), "camera_hz"),
        (dict(misidentify_frames=(5, 2)), "misidentify_frames"),
    ],
)
def test_bad_fault_settings_are_rejected_with_their_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FaultConfig(**kwargs)


# ------------------------------------------------------------------------------ recordings
def test_recorded_keypoints_round_trip_and_play_back(tmp_path):
    times = np.arange(5) / 30.0
    frames = np.random.default_rng(0).uniform(-1, 1, (5, 17, 4))
    frames[2, 3] = np.nan
    path = tmp_path / "kp.jsonl"
    write_keypoints(path, times, frames)
    t, f = read_keypoints(path)
    np.testing.assert_allclose(t, times, atol=1e-6)
    np.testing.assert_allclose(f, frames, atol=1e-6)
    # plain lists, without times: 1/fps apart
    path2 = tmp_path / "plain.jsonl"
    path2.write_text("\n".join(json.dumps(fr.tolist()) for fr in np.nan_to_num(frames)) + "\n")
    t2, _ = read_keypoints(path2, fps=10)
    np.testing.assert_allclose(t2, np.arange(5) / 10)
    source = RecordedSource(path)
    np.testing.assert_allclose(source.at(np.array([0.0, 0.034, 0.2]))[:, 0, :3], [
        frames[0, 0, :3], frames[1, 0, :3], frames[1, 0, :3]  # 0.2 s loops to 0.033
    ], atol=1e-6)  # fmt: skip


@pytest.mark.parametrize(
    "line, message",
    [
        ("{not json", ":1: not JSON"),
        ("[[1, 2, 3, 1]]", ":1: a frame is a list of 17"),
        ('{"t": 0}', ":1: an object needs a 'keypoints'"),
        ("[" + ",".join(["[1, 2, 3]"] * 17) + "]", ":1: keypoint 0 must be"),
        ("[" + ",".join(['[1, "a", 3, 1]'] * 17) + "]", ":1: keypoint 0 is not all numbers"),
    ],
)
def test_a_bad_recording_says_where(tmp_path, line, message):
    path = tmp_path / "bad.jsonl"
    path.write_text(line + "\n")
    with pytest.raises(RecordingError, match=message):
        read_keypoints(path)


def test_the_simulation_can_show_the_camera_a_recording(tmp_path):
    times = np.arange(50) * DT
    frames = np.zeros((50, 17, 4))
    frames[..., 0] = 0.4 + times[:, None]
    frames[..., 1] = 0.5
    frames[..., 3] = 0.9
    path = tmp_path / "kp.jsonl"
    write_keypoints(path, times, frames)
    core = Supervised(1, config=TaskConfig(skeleton=None))
    core.task.skeleton_feed = RecordedFeed(1, RecordedSource(path))
    core.reset(0, np.random.default_rng(0))
    for k in range(1, 20):
        core.step(np.zeros((1, 2)))
        np.testing.assert_allclose(core.task.keypoints[0, :, 0], 0.4 + k * DT, atol=1e-9)


# ----------------------------------------------------------------------- the supervisor side
class Blackout:
    """A feed that loses the whole skeleton on the given ticks (and is otherwise exact)."""

    def __init__(self, lost: set[int]):
        self.lost = lost

    def reset(self, rows, rng):
        pass

    def observe(self, truth, rows, t, tcp):
        out = truth.copy()
        for i, tick in enumerate(np.rint(np.asarray(t) / DT).astype(int)):
            if tick in self.lost:
                out[i] = np.nan
        return out


def test_lost_tracking_makes_the_human_pending_then_ends_it_and_nothing_fires_on_it():
    short = set(range(120, 125))  # under the model's pending limit of 10 ticks
    long = set(range(140, 160))  # over it
    core = Supervised(1)
    core.task.skeleton_feed = Blackout(short | long)
    core.reset(0, np.random.default_rng(0), "cooperative-left")
    expert = ScriptedExpert(core.task.physics.start)
    human_events, fired_when_lost = [], []
    for tick in range(1, 200):
        _, _, fb = core.step(expert(core.task.observation()))
        human_events += [(tick, e.kind) for e in fb.events(skip=("update",)) if e.name == "Human"]
        if tick in short | long:
            fired_when_lost += [f["condition"] for f in fb.fired(0)]
        if fb.terminate[0]:
            break
    assert human_events[:5] == [
        (120, "pending"),
        (125, "continue"),  # back within the pending limit: the same observation goes on
        (140, "pending"),
        (150, "end"),  # 10 ticks pending: it ends (docs/language.md, Observations)
        (160, "new"),  # seen again: a new observation
    ], human_events
    assert "Safety distance" not in fired_when_lost


class ReachIn(Blackout):
    """On the given ticks the worker's wrist is 5 cm from the TCP: seen, or with the whole
    skeleton lost."""

    def __init__(self, ticks: set[int], seen: bool):
        super().__init__(set() if seen else ticks)
        self.ticks = ticks

    def observe(self, truth, rows, t, tcp):
        out = truth.copy()
        for i, tick in enumerate(np.rint(np.asarray(t) / DT).astype(int)):
            if tick in self.ticks:
                out[i, 9] = tcp[i] + np.array([0.05, 0.0, 0.0])
        return super().observe(out, rows, t, tcp)


@pytest.mark.parametrize("seen", [True, False])
def test_nothing_fires_on_unknown_data(seen):
    """A reach towards the TCP mid-extraction is a safety failure when the tracker sees it;
    when the tracker has lost the worker, nothing is judged on the missing data."""
    core = Supervised(1)
    core.task.skeleton_feed = ReachIn(set(range(130, 136)), seen)
    core.reset(0, np.random.default_rng(0), "cooperative-left")
    expert = ScriptedExpert(core.task.physics.start)
    fired = []
    for tick in range(1, 137):
        _, _, fb = core.step(expert(core.task.observation()))
        fired += [(tick, f["condition"], f["value"]) for f in fb.fired(0)]
        if fb.terminate[0]:
            break
    assert 0.0 < core.task.physics.progress[0] < 1.0  # it was extracting at tick 130
    safety = [f for f in fired if f[1] == "Safety distance"]
    if seen:
        assert safety and {tick for tick, *_ in safety} == {130} and fb.terminate[0] == 2
    else:
        assert safety == [] and fb.terminate[0] == 0
        assert all(value > -50 for tick, _, value in fired if tick >= 130)


# ----------------------------------------------------------------------------- over Zenoh
def test_the_relay_answers_every_truth_frame_over_zenoh(tmp_path):
    port = free_port()
    cmd = [sys.executable, "-m", "cep_supervisor.cli", "skeleton", "--noise", "0",
           "--latency", "1", "--listen", f"tcp/127.0.0.1:{port}"]  # fmt: skip
    relay = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "relaying" in relay.stdout.readline()
        feed = ZenohSkeleton.connect(f"tcp/127.0.0.1:{port}", env_base=7, timeout=10)
        core = Supervised(2, config=TaskConfig(skeleton=None))
        core.task.skeleton_feed = feed
        core.reset([0, 1], np.random.default_rng(0), "cooperative-right")
        previous = core.task.worker.keypoints.copy()
        assert np.isnan(core.task.keypoints).all()  # latency 1: nothing at the first frame
        # a malformed frame: rejected, counted, and the relay goes on
        feed.z.put("cep/7/skeleton/truth", b"\x93not a frame")
        for _ in range(60):
            core.step(np.zeros((2, 2)))
            np.testing.assert_allclose(core.task.keypoints, previous, atol=1e-12)
            previous = core.task.worker.keypoints.copy()
        feed.close()
    finally:
        relay.terminate()
        try:
            out, _ = relay.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            relay.kill()  # (not left running past the test that failed on it)
            relay.communicate()
            raise
    counters = json.loads(out.strip().splitlines()[-1])
    assert counters == {"frames_in": 2 * 61 + 1, "frames_out": 2 * 61, "rejected": 1}


def test_a_recording_is_sent_to_the_skeleton_key(tmp_path):
    port = free_port()
    path = tmp_path / "kp.jsonl"
    frames = np.zeros((12, 17, 4))
    frames[..., 3] = 1.0
    write_keypoints(path, np.arange(12) / 30.0, frames)
    got = []
    with zenoh.open(make_config(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"]))) as session:
        sub = session.declare_subscriber(
            "cep/cam1/skeleton", lambda s: got.append(P.unpack(s.payload.to_bytes()))
        )
        out = subprocess.run(
            [sys.executable, "-m", "cep_supervisor.cli", "skeleton", "--from", str(path),
             "--env", "cam1", "--noise", "0", "--fast", "--loops", "2",
             "--connect", f"tcp/127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        deadline = time.monotonic() + 5
        while len(got) < 24 and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    assert out.returncode == 0, out.stderr
    assert "sent 24 frames" in out.stdout
    assert [m["frame"] for m in got] == list(range(24))
    assert got[0]["keypoints"][0] == [0.0, 0.0, 0.0, 1.0]


def test_frame_messages_carry_nil_for_untracked_keypoints():
    kp = np.zeros((17, 3))
    kp[4] = np.nan
    msg = frame_message("e", 0.5, 50, kp)
    assert msg["keypoints"][4] is None and msg["keypoints"][0] == [0.0, 0.0, 0.0, 1.0]


def test_the_agent_sees_the_last_tracked_keypoints_while_tracking_is_lost():
    from cep_supervisor.adapters.sim.task import OBS

    core = Supervised(1)
    core.task.skeleton_feed = Blackout(set(range(30, 40)))
    core.reset(0, np.random.default_rng(0), "cooperative-left")
    for tick in range(1, 45):
        core.step(np.zeros((1, 2)))
        obs = core.task.observation()[0, OBS["keypoints"]].reshape(17, 3)
        if tick == 29:
            held = obs.copy()
        if 30 <= tick < 40:
            assert np.isnan(core.task.keypoints).all()  # the sample fields: unknown
            np.testing.assert_array_equal(obs, held)  # the agent: the last tracked view
    live = core.task.keypoints[0] - core.task.physics.tcp[0]
    np.testing.assert_allclose(obs, live, atol=1e-6)  # tracked again: the live view
