"""The skeleton feed's robot self-filter: each rule, the harder misidentifications it must
handle (a phantom on the robot, identity swaps), and the worker's hand really on the robot,
which it must pass on."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cep_supervisor.adapters.camera_skeleton import links
from cep_supervisor.adapters.camera_skeleton.coco import BONES, STANDING
from cep_supervisor.adapters.camera_skeleton.feed import (
    CameraSkeleton,
    FaultConfig,
    phantom_skeleton,
)
from cep_supervisor.adapters.camera_skeleton.selffilter import FilterConfig, SelfFilter
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import Supervised
from cep_supervisor.adapters.sim.worker import FACING, FLOOR_Z, REACH_IN, SPOTS

DT = 0.01
TCP = np.array([0.65, -0.05, 0.04])
RIGHT_WRIST, RIGHT_ELBOW = 10, 8


def body(spot=SPOTS["left"]) -> np.ndarray:
    """(17, 3): the worker standing at `spot`, facing the part, as the simulation poses it."""
    yaw = np.arctan2(FACING[1] - spot[1], FACING[0] - spot[0])
    c, s = np.cos(yaw), np.sin(yaw)
    kp = STANDING + np.array([0.0, 0.0, FLOOR_Z])
    return np.stack(
        [spot[0] + c * kp[:, 0] - s * kp[:, 1], spot[1] + s * kp[:, 0] + c * kp[:, 1], kp[:, 2]],
        axis=1,
    )


class Feed:
    """One environment's feed (no tracker noise) stepped a frame at a time."""

    def __init__(self, tcp=TCP, faults=None, **rules):
        self.feed = CameraSkeleton(1, faults or FaultConfig(noise=0.0), DT, FilterConfig(**rules))
        self.feed.reset([0], np.random.default_rng(0))
        self.tcp = np.asarray(tcp, dtype=np.float64)[None]
        self.tick = 0

    def frame(self, keypoints) -> np.ndarray:
        out = self.feed.observe(np.asarray(keypoints)[None], np.array([0]),
                                np.array([self.tick * DT]), self.tcp)[0]  # fmt: skip
        self.tick += 1
        return out


def hand_on_the_robot():
    """The worker at the left spot, and a TCP whose forearm runs through its right wrist."""
    kp = body()
    tcp = kp[RIGHT_WRIST] + np.array([0.0, 0.0, -0.05])
    assert links.distance(kp[None], tcp[None])[0, RIGHT_WRIST] < 0  # in the link's capsule
    return kp, tcp


def test_the_bone_rule_removes_a_keypoint_on_the_robot_that_breaks_its_bone():
    kp, tcp = hand_on_the_robot()
    feed = Feed(tcp, motion=False)
    for _ in range(10):
        np.testing.assert_array_equal(feed.frame(kp), kp)  # a hand on the robot: passed on
    broken = kp.copy()
    broken[RIGHT_WRIST] = links.along(tcp[None], np.array([[0.7]]))[0, 0]  # up the arm
    assert links.distance(broken[None], tcp[None])[0, RIGHT_WRIST] < 0.1
    out = feed.frame(broken)
    assert np.isnan(out[RIGHT_WRIST]).all() and feed.feed.filtered[0, RIGHT_WRIST]
    others = np.arange(17) != RIGHT_WRIST
    np.testing.assert_array_equal(out[others], kp[others])
    np.testing.assert_array_equal(feed.frame(kp), kp)  # back where the bone fits
    # without the rule the broken bone passes
    feed = Feed(tcp, motion=False, bones=False)
    for _ in range(10):
        feed.frame(kp)
    np.testing.assert_array_equal(feed.frame(broken), broken)


def test_the_motion_rule_removes_a_jump_onto_the_robot_and_follows_a_motion_onto_it():
    kp, tcp = hand_on_the_robot()
    kp = kp.copy()
    far = kp.copy()
    far[RIGHT_WRIST] += np.array([0.0, 0.3, 0.0])  # the hand 0.3 m off the robot
    jumped = kp.copy()
    feed = Feed(tcp, bones=False)
    for _ in range(10):
        np.testing.assert_array_equal(feed.frame(far), far)
    assert np.isnan(feed.frame(jumped)[RIGHT_WRIST]).all()  # 0.3 m in one frame
    # it stays there: removed until it has fitted for `reacquire` (0.5 s), then taken back
    config = feed.feed.self_filter.config
    held = [np.isnan(feed.frame(jumped)[RIGHT_WRIST]).all() for _ in range(60)]
    first_back = held.index(False) + 1  # frames after the jump, which itself did not fit
    assert first_back == round(config.reacquire / DT) + 1 and not any(held[first_back:])
    # the same hand moving onto the robot at 1 m/s is followed all the way
    feed = Feed(tcp, bones=False)
    for _ in range(10):
        feed.frame(far)
    for k in range(1, 31):
        step = far.copy()
        step[RIGHT_WRIST] = far[RIGHT_WRIST] + (kp[RIGHT_WRIST] - far[RIGHT_WRIST]) * k / 30
        np.testing.assert_array_equal(feed.frame(step), step)
    # with the rule off the jump passes
    feed = Feed(tcp, bones=False, motion=False)
    for _ in range(10):
        feed.frame(far)
    np.testing.assert_array_equal(feed.frame(jumped), jumped)


def test_the_confidence_rule_removes_an_uncertain_keypoint_on_the_robot_only():
    kp, tcp = hand_on_the_robot()
    truth = np.concatenate([kp, np.ones((17, 1))], axis=1)
    feed = Feed(tcp)
    # first seen on the robot, the hand is believed once it has fitted the body for 0.5 s
    warmup = [np.isfinite(feed.frame(truth)).all() for _ in range(60)]
    assert not warmup[0] and all(warmup[-5:])
    doubt = truth.copy()
    doubt[[RIGHT_WRIST, RIGHT_ELBOW], 3] = 0.6  # tracked (above 0.5), not sure
    assert links.distance(kp[None], tcp[None])[0, RIGHT_ELBOW] > 0.1  # the elbow is off it
    out = feed.frame(doubt)
    assert np.isnan(out[RIGHT_WRIST]).all()
    np.testing.assert_array_equal(out[RIGHT_ELBOW], kp[RIGHT_ELBOW])
    feed = Feed(tcp, confidence=False)
    for _ in range(60):
        feed.frame(truth)
    np.testing.assert_array_equal(feed.frame(doubt), kp)


def test_a_skeleton_mostly_on_the_robot_and_implausible_is_a_lost_frame():
    kp = body()
    phantom = phantom_skeleton(TCP[None], np.array([1.0]))[0]
    on = links.distance(phantom[None], TCP[None])[0] <= 0.1
    assert 0.5 < on.mean() < 1.0  # most of it on the robot, some of it off
    feed = Feed()
    for _ in range(10):
        feed.frame(kp)
    for _ in range(40):
        assert np.isnan(feed.frame(phantom)).all() and feed.feed.self_filter.lost[0]
    np.testing.assert_array_equal(feed.frame(kp), kp)  # the worker again
    # without the rule, the phantom's keypoints off the robot would pass
    feed = Feed(lost_frames=False)
    for _ in range(10):
        feed.frame(kp)
    out = feed.frame(phantom)
    np.testing.assert_array_equal(np.isfinite(out).all(axis=1), ~on)


@given(
    offset=st.tuples(st.floats(-3, -1.5), st.floats(-3, 3), st.floats(-1, 1)),
    scale=st.floats(0.5, 2.0),
    seed=st.integers(0, 2**16),
)
@settings(max_examples=40, deadline=None)
def test_keypoints_off_the_robot_are_never_removed(offset, scale, seed):
    """Whatever they do (jump, break every bone, doubt), keypoints more than the margin away
    from every link pass unchanged."""
    rng = np.random.default_rng(seed)
    frames = [
        body() * scale + np.array(offset) + rng.uniform(-0.5, 0.5, (17, 3)) for _ in range(20)
    ]
    assume(all((links.distance(kp[None], TCP[None])[0] > 0.1).all() for kp in frames))
    feed = Feed()
    for kp in frames:
        truth = np.concatenate([kp, rng.uniform(0.5, 1.0, (17, 1))], axis=1)
        np.testing.assert_array_equal(feed.frame(truth), kp)


def test_the_filter_is_one_batch_over_the_environments():
    """N environments filtered together give each what it would get alone."""
    rng = np.random.default_rng(3)
    n, frames = 6, 60
    tcp = TCP + rng.uniform(-0.05, 0.05, (n, 3))
    start = np.array([body() + rng.uniform(-0.3, 0.3, 3) for _ in range(n)])
    kps = start[None] + np.cumsum(rng.uniform(-0.02, 0.02, (frames, n, 17, 3)), axis=0)
    jump = rng.random((frames, n, 17)) < 0.05  # some keypoints jump onto the robot
    on_robot = links.link_points(tcp, 17)
    kps = np.where(jump[..., None], on_robot[None], kps)
    together, alone = SelfFilter(n), [SelfFilter(1) for _ in range(n)]
    removed = 0
    for f in range(frames):
        t = np.full(n, f * DT)
        conf = np.ones((n, 17))
        out = together.apply(np.arange(n), kps[f], conf, t, tcp)
        removed += together.removed.sum()
        for i in range(n):
            one = alone[i].apply(np.array([0]), kps[f, i : i + 1], conf[i : i + 1], t[i : i + 1],
                                 tcp[i : i + 1])  # fmt: skip
            np.testing.assert_array_equal(out[i], one[0])
    assert removed > 0


# ---------------------------------------------------------------------- the tracker's faults
def test_the_phantom_has_the_workers_bone_lengths_and_lies_along_the_robot():
    tcp = np.array([TCP, [0.6, 0.1, 0.04]])
    scale = np.array([1.0, 1.1])
    phantom = phantom_skeleton(tcp, scale)
    for a, b in BONES:
        worker = np.linalg.norm(STANDING[a] - STANDING[b]) * scale
        length = np.linalg.norm(phantom[:, a] - phantom[:, b], axis=1)
        # exact where the bone runs along one link; shorter over the robot's elbow (the torso)
        assert np.all(np.abs(length - worker) <= 0.2 * worker), (a, b)
    on = links.distance(phantom, tcp) <= 0.1
    assert (on.sum(axis=1) >= 11).all()
    np.testing.assert_allclose(np.linalg.norm(phantom[:, 9] - tcp, axis=1), 0.03 * scale)


@pytest.mark.parametrize("kind", ["phantom", "swap"])
def test_a_phantom_or_a_swap_replaces_the_whole_skeleton_for_a_while(kind):
    kp = body()
    faults = FaultConfig(noise=0.0, **{kind: 0.05})
    feed = CameraSkeleton(1, faults, DT, self_filter=None)
    feed.reset([0], np.random.default_rng(2))
    lengths, shown = [], []
    for k in range(600):
        idle = feed._misid_left[0] == 0
        out = feed.observe(kp[None], np.array([0]), np.array([k * DT]), TCP[None])[0]
        if idle and feed._misid_left[0] > 0:  # one began: its drawn length, this frame on
            lengths.append(feed._misid_left[0] + 1)
        phantom = feed.misidentified[0]
        assert phantom.sum() in (0, 17)
        shown.append(phantom.any())
        if phantom.any():
            np.testing.assert_allclose(out, phantom_skeleton(TCP[None], feed._phantom_scale)[0])
        else:
            np.testing.assert_array_equal(out, kp)
    assert len(lengths) >= 5 and min(lengths) >= 10 and max(lengths) <= 40
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, shown, 0])))[::2]  # phantom stretches
    if kind == "phantom":  # the phantom throughout (back-to-back ones join)
        assert runs.min() >= 10 or runs[-1] == runs.min()
    else:  # identity swaps: a few frames of phantom, a few of the worker
        assert runs.max() <= faults.swap_frames[1] and len(runs) > len(lengths)


@pytest.mark.parametrize(
    "faults",
    [dict(misidentify=0.05), dict(phantom=0.05), dict(swap=0.05)],
    ids=lambda f: next(iter(f)),
)
def test_the_filter_removes_every_misidentification_and_nothing_of_the_worker(faults):
    kp = body()
    feed = Feed(faults=FaultConfig(noise=0.02, **faults))
    misplaced = passed_real = 0
    for _ in range(800):
        out = feed.frame(kp)
        mis = feed.feed.misidentified[0]
        shown = np.isfinite(out).all(axis=1)
        misplaced += int((mis & shown).sum())
        passed_real += int((~mis & shown).sum())
        if not mis.any():
            assert shown.all()  # the worker is never hidden
    assert misplaced == 0 and passed_real > 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(margin=-1), "margin"),
        (dict(min_confidence=2), "min_confidence"),
        (dict(bone_warmup=0), "bone_warmup"),
        (dict(lost_fraction=1.5), "lost_fraction"),
    ],
)
def test_bad_filter_settings_are_rejected_with_their_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FilterConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, message",
    [(dict(phantom=0.7, swap=0.5), "at most 1"), (dict(swap_frames=(3, 1)), "swap_frames")],
)
def test_bad_phantom_settings_are_rejected_with_their_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FaultConfig(**kwargs)


# ------------------------------------------------------------------------------ the worker
def test_a_real_hand_on_the_robot_still_fires_the_safety_condition_with_the_filter_on():
    """The worker reaches for the robot's gripper mid-extraction, keeping every bone's
    length, through the tracker's noise and the self-filter: the model's safety condition
    ends every episode, on a hand the filter counts as on the robot, and passes on."""
    n = 16
    core = Supervised(n)
    feed = core.task.skeleton_feed
    margin = feed.self_filter.config.margin  # on by default
    core.reset(np.arange(n), np.random.default_rng(5), REACH_IN)
    expert = ScriptedExpert(core.task.physics.start)
    ended = np.zeros(n, dtype=bool)
    arms = [(5, 7), (7, 9), (6, 8), (8, 10)]
    standing = [np.linalg.norm(STANDING[a] - STANDING[b]) for a, b in arms]
    while not ended.all() and core.task.step_count[0] < 600:
        _, _, fb = core.step(expert(core.task.observation()))
        reaching = core.task.worker.reach > 0
        kp = core.task.worker.keypoints[reaching]
        for (a, b), length in zip(arms, standing, strict=True):  # anatomically consistent
            np.testing.assert_allclose(np.linalg.norm(kp[:, a] - kp[:, b], axis=1), length)
        for i in np.flatnonzero((fb.terminate != 0) & ~ended):
            ended[i] = True
            assert fb.terminate[i] == 2 and reaching[i]
            assert "Safety distance" in {f["condition"] for f in fb.fired(i)}
            seen = core.task.keypoints[i]
            nearest = np.nanargmin(np.linalg.norm(seen - core.task.physics.tcp[i], axis=1))
            assert links.distance(seen[None], core.task.physics.tcp[i : i + 1])[0, nearest] < margin
    assert ended.all()
    assert feed.self_filter.counters["keypoints_removed"] == 0


def test_the_compiled_near_test_is_the_capsule_distance_of_links():
    # points around the arm at random TCPs (some unknown), many close to the margin: the
    # filter's compiled test says "near" exactly where links.distance is within the margin
    rng = np.random.default_rng(5)
    k = 400
    tcp = np.column_stack(
        [rng.uniform(0.3, 0.9, k), rng.uniform(-0.4, 0.4, k), rng.uniform(0, 0.2, k)]
    )
    tcp[::37] = np.nan
    kp = rng.uniform([-0.3, -0.7, -0.3], [1.1, 0.7, 0.9], (k, 17, 3))
    kp[::5, 3] = np.nan
    f = SelfFilter(k)
    near = f._near(kp, tcp)
    distance = links.distance(kp, tcp, f.config.arm)
    np.testing.assert_array_equal(near, distance <= f.config.margin)
    assert 0 < near.sum() < near.size
    # the points within a millimetre of the margin are among them
    edge = np.isclose(distance, f.config.margin, atol=1e-3)
    assert edge.any() and (near[edge] == (distance[edge] <= f.config.margin)).all()
