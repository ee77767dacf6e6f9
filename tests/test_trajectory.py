"""Trajectory constraints: Arc and Fuzzy (docs/language.md), alone and through the engine."""

import math

import numpy as np
import pytest
from conftest import admit

from cep_supervisor import ModelError, Supervisor, compile_model, load_model
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.engine import trajectory as T
from cep_supervisor.service.session import Session

pytestmark = pytest.mark.usefixtures("backend")  # on both executors


def plane_basis(normal):
    normal = np.asarray(normal, dtype=float)
    normal = normal / np.linalg.norm(normal)
    helper = [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]
    a = np.cross(normal, helper)
    a /= np.linalg.norm(a)
    return a, np.cross(normal, a), normal


def arc(angle_deg, radius, normal=(0, 0, 1), n=50, noise=0.0, seed=0, start=0.3):
    """Points on an arc turning `angle_deg` counter-clockwise about `normal`."""
    a, b, _ = plane_basis(normal)
    th = start + np.radians(np.linspace(0.0, angle_deg, n))
    pts = np.array([0.5, -0.1, 0.2]) + radius * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)
    return pts + np.random.default_rng(seed).uniform(-noise, noise, pts.shape)


def features(points):
    angle, radius, length = T.arc_features(T.stats_of_path(points))
    return angle[0], radius[0], length[0]


def seen_from_up(angle, normal):
    """The expected signed angle: docs/language.md orients the normal to +z (vertical: +x, then
    +y)."""
    n = np.asarray(normal, dtype=float)
    for axis in (2, 0, 1):
        if abs(n[axis]) > 1e-12:
            return angle if n[axis] > 0 else -angle
    raise AssertionError


@pytest.mark.parametrize("angle", [60.0, -90.0, 150.0, -240.0, 330.0])
@pytest.mark.parametrize("radius", [0.03, 0.1, 0.4])
@pytest.mark.parametrize(
    "normal", [(0, 0, 1), (0.3, -0.2, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (1, 1, 0.2)]
)
def test_synthetic_arcs_in_tilted_planes(angle, radius, normal):
    pts = arc(angle, radius, normal)
    got_angle, got_radius, got_length = features(pts)
    assert got_angle == pytest.approx(seen_from_up(angle, normal), abs=1.0)
    assert got_radius == pytest.approx(radius, abs=1e-3)
    assert got_length == pytest.approx(np.linalg.norm(pts[-1] - pts[0]), abs=1e-9)


@pytest.mark.parametrize("direction", [(1, 0, 0), (0.2, -1, 0.1), (0, 0, 1), (-1, -1, 0)])
def test_straight_paths_have_no_angle_and_infinite_radius(direction):
    pts = np.linspace([0.6, 0.0, 0.1], np.array([0.6, 0.0, 0.1]) + 0.2 * np.array(direction), 30)
    angle, radius, length = features(pts)
    assert angle == 0.0 and math.isinf(radius)
    assert length == pytest.approx(0.2 * np.linalg.norm(direction))


@pytest.mark.parametrize("seed", range(10))
def test_noisy_arcs(seed):
    # noise of up to 0.002 m per coordinate, as the tracker's; 100 points over 120 degrees
    pts = arc(-120.0, 0.1, (0.1, 0.1, 1), n=100, noise=0.002, seed=seed)
    angle, radius, _ = features(pts)
    assert angle == pytest.approx(-120.0, abs=4.0)
    assert radius == pytest.approx(0.1, abs=3e-3)


def test_the_angle_accumulates_past_180_degrees():
    # the same end points, once a short way round and once the long way round
    short = features(arc(90.0, 0.1))[0]
    long = features(arc(-270.0, 0.1))[0]
    assert short == pytest.approx(90.0, abs=1e-6) and long == pytest.approx(-270.0, abs=1e-6)


def class_angle(i, j):
    u, v = T.UNIT_CLASSES[i], T.UNIT_CLASSES[j]
    return math.degrees(math.acos(max(-1.0, min(1.0, float(u @ v)))))


@pytest.mark.parametrize("k", range(26))
def test_each_class_direction(k):
    degree = T.fuzzy_membership(T.CLASSES[k][None] * 0.1)[0]
    assert degree[k] == pytest.approx(100.0, abs=1e-3)
    for j in range(26):
        # the documented degree: 100 * (1 - angle / 45 deg), 0 beyond 45 deg
        expected = max(0.0, 100.0 * (1.0 - class_angle(k, j) / 45.0))
        assert degree[j] == pytest.approx(expected, abs=1e-3), (k, j)
    # a face diagonal's neighbours: the corners at 35.26 deg hold 21.6
    if k == 6:
        assert degree[18] == pytest.approx(21.64, abs=0.01)


def test_halfway_between_two_classes():
    d = np.array([[1.0, math.tan(math.radians(22.5)), 0.0]])
    degree = T.fuzzy_membership(d)[0]
    assert degree[0] == pytest.approx(50.0, abs=1e-6) and degree[6] == pytest.approx(50.0, abs=1e-6)


def test_unknown_with_few_points_or_a_short_movement():
    fuzzy = tuple(((">=", 0.0),) for _ in range(26))
    for pts in (arc(90, 0.1, n=2), arc(0.5, 0.1, n=20)):  # 2 points; 0.9 mm of movement
        found = T.features(T.stats_of_path(pts), epsilon=0.005)
        t, f = T.evaluate(found, (("<", 400.0), ("<", 9.0), ("<", 9.0)), fuzzy)
        assert not t[0] and not f[0]
    t, f = T.evaluate(T.features(T.stats_of_path(arc(90, 0.1)), epsilon=0.005), None, fuzzy)
    assert t[0] and not f[0]


MODEL = """
[model]
name = "paths"
dt = 0.01

[action]
names = ["dx"]

[observations.R.properties]
Go = "go"

[observations.Path]
fuzzy = "pos"
epsilon = 0.01

[steps.Move]
instances = { r = "R" }
general = "r.Go == 1"

[situations.Always]

[[solutions]]
situation = "Always"
step = "Move"
instances = { path = "FUZZY::Path" }

  [[solutions.conditions]]
  name = "left turn"
  constraint = "path.Arc(>45.0, <0.2, <1.0)"
  reward = 1
  penalty = -1

  [[solutions.conditions]]
  name = "heading +y"
  constraint = "path.Fuzzy({fuzzy})"
  reward = 2
""".replace("{fuzzy}", ", ".join(">=50.0" if k == 2 else ">=0.0" for k in range(26)))


def test_the_path_is_kept_per_step_interval():
    sup = Supervisor(compile_model(MODEL), n_envs=1)
    pts = arc(90.0, 0.1, n=30, start=-3 * math.pi / 4)  # turning left; the chord is +y

    def run(points, go):
        out = []
        for p in points:
            fb = sup.step({"pos": p[None], "go": np.array([go])}, step=[len(out)])
            out.append([f["condition"] for f in fb.fired(0)])
        return out

    fired = run(pts, 1.0)
    assert fired[0] == fired[1] == []  # fewer than 3 points: unknown
    assert fired[-1] == ["left turn", "heading +y"]
    # the step ends and starts again: a new path, judged afresh (straight: the Arc fails)
    run(pts[-1:], 0.0)
    line = np.linspace([0.5, 0.0, 0.2], [0.7, 0.0, 0.2], 10)
    fired = run(line, 1.0)
    assert fired[-1] == ["left turn"]  # penalty; heading +x, so no Fuzzy reward
    assert sup.step({"pos": line[-1:], "go": np.array([1.0])}, step=[99]).reward[0] == -1


def test_trajectory_constraint_type_errors():
    bad = MODEL.replace(
        'general = "r.Go == 1"',
        'general = "r.Go == 1"\ninstances = { r = "R", path = "FUZZY::Path" }\n'
        'end = "path.Arc(>1, <1, <1)"',
    ).replace('instances = { r = "R" }\n', "")
    with pytest.raises(ModelError, match="belong in the conditions and corrections"):
        compile_model(bad)
    with pytest.raises(ModelError, match="not a FUZZY:: trajectory"):
        compile_model(
            MODEL.replace(
                'constraint = "path.Arc', 'instances = { r = "R" }\n  constraint = "r.Arc'
            )
        )
    with pytest.raises(ModelError, match="3-D field"):
        compile_model(
            MODEL.replace(
                "[observations.R.properties]",
                "[fields]\npos = [2]\ngo = []\n\n[observations.R.properties]",
            )
        )


def place_rewards(after_extraction):
    """Approach verdicts of the HRI model on a cooperative-left episode whose Place path is
    replaced by `after_extraction(tcp) -> next tcp`."""
    msgs = hri_episode("cooperative-left")[:42]
    tcp = np.array(msgs[-1]["fields"]["tcp"])
    for step in range(42, 100):
        prev, tcp = tcp, after_extraction(tcp)
        msg = {**msgs[-1], "step": step, "seq": step, "t": step * 0.01, "reset": False}
        msg["fields"] = {**msg["fields"], "tcp": tcp.tolist(), "tcp_prev": prev.tolist()}
        msgs.append(msg)
    results = admit(Session(Supervisor(load_model("hri_disassembly"))), msgs)
    return [
        next((f["value"] for f in r.feedback["fired"] if f["condition"] == "Approach"), None)
        for r in results[40:]
    ]


def test_hri_place_leaving_in_the_wrong_direction_earns_minus_two():
    # from the end of the extraction, straight on along +x: away from the cube
    got = place_rewards(lambda tcp: tcp + np.array([0.005, 0.0, 0.0]))
    # ticks 40-41: Place has begun (disp <= -0.1), fewer than 3 points or under 5 mm
    assert got[:2] == [None, None]
    assert got[2:] == [-2.0] * (len(got) - 2)


def test_hri_place_along_the_intended_path():
    results = admit(
        Session(Supervisor(load_model("hri_disassembly"))), hri_episode("cooperative-left")
    )
    approach = [
        next((f["value"] for f in r.feedback["fired"] if f["condition"] == "Approach"), None)
        for r in results
    ]
    # unknown until Place has 3 points; then the path is judged every tick: while it is still
    # straight or bulging out it is not yet the curve (-2), once it is (from tick 80) it earns
    # +1 on every tick until the cube is reached
    assert approach[:42] == [None] * 42
    assert approach[42:80] == [-2.0] * 38
    assert approach[80:] == [1.0] * (len(approach) - 80)
    assert results[-1].feedback["terminate"] == "success"


def random_arcs(rng, k: int) -> list[np.ndarray]:
    return [
        arc(
            float(rng.uniform(30, 300)),
            float(rng.uniform(0.02, 0.5)),
            rng.normal(size=3),
            n=int(rng.integers(5, 80)),
            noise=float(rng.uniform(0, 0.003)),
            seed=int(rng.integers(1000)),
        )
        for _ in range(k)
    ]


def test_a_large_batch_fits_as_each_path_alone():
    """Past EIGH_ROWS rows the plane comes from the closed form, below from LAPACK: the two
    give the same fit."""
    paths = random_arcs(np.random.default_rng(3), T.EIGH_ROWS + 20)
    alone = [T.stats_of_path(p) for p in paths]
    batch = T.fit({k: np.concatenate([s[k] for s in alone]) for k in alone[0]})
    for key in ("normal", "centre", "radius", "angle"):
        each = np.concatenate([T.fit(s)[key] for s in alone])
        np.testing.assert_allclose(batch[key], each, rtol=1e-7, atol=1e-9)


def test_straight_paths_in_a_large_batch_are_straight():
    """Past EIGH_ROWS rows the plane comes from the closed form, whose eigenvalues are not
    accurate to the straightness threshold: a straight path must still have no angle and an
    infinite radius, as it has alone (horizontal ones too, a TCP at constant height)."""
    rng = np.random.default_rng(0)
    stats = []
    for i in range(T.EIGH_ROWS + 72):
        d = rng.normal(size=3)
        d[2] *= i % 2  # every other one horizontal
        start = rng.uniform(-0.5, 0.5, 3)
        end = start + 0.15 * d / np.linalg.norm(d)
        stats.append(T.stats_of_path(np.linspace(start, end, int(rng.integers(5, 60)))))
    batch = T.fit({k: np.concatenate([s[k] for s in stats]) for k in stats[0]})
    assert np.isinf(batch["radius"]).all() and (batch["angle"] == 0.0).all()


def test_short_arcs_of_large_radius_in_a_large_batch_fit_as_alone():
    """A few millimetres of a circle of metres: the two smallest principal variances are close,
    where the closed form's normal is poor; a large batch must still fit each path as it is
    fitted alone."""
    rng = np.random.default_rng(3)
    stats, alone = [], []
    for _ in range(T.EIGH_ROWS + 72):
        radius, chord = 10 ** rng.uniform(-1, 1), 10 ** rng.uniform(-3, -2)
        span = 2 * np.arcsin(chord / (2 * radius))
        theta = np.linspace(0, span, int(rng.integers(20, 400)))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))  # a random orientation
        flat = np.stack([radius * np.cos(theta), radius * np.sin(theta), 0 * theta], 1)
        stats.append(T.stats_of_path(flat @ q.T + rng.uniform(-1, 1, 3)))
        alone.append(T.fit(stats[-1]))
    batch = T.fit({k: np.concatenate([s[k] for s in stats]) for k in stats[0]})
    for key in ("radius", "angle"):
        each = np.concatenate([a[key] for a in alone])
        np.testing.assert_allclose(batch[key], each, rtol=1e-6)


def test_the_plane_is_the_svd_plane():
    """The fitted normal equals the smallest right singular vector of the centred points."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        normal = rng.normal(size=3)
        pts = arc(
            float(rng.uniform(30, 300)),
            float(rng.uniform(0.02, 0.5)),
            normal,
            n=int(rng.integers(5, 80)),
            noise=float(rng.uniform(0, 0.003)),
            seed=int(rng.integers(1000)),
        )
        got = T.fit(T.stats_of_path(pts))["normal"][0]
        want = np.linalg.svd(pts - pts.mean(axis=0))[2][-1]
        assert abs(abs(float(got @ want)) - 1.0) < 1e-6
