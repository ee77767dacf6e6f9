"""The MuJoCo scene and its compliant controller: real physics, no supervisor."""

from __future__ import annotations

import numpy as np
import pytest

from cep_supervisor.adapters.sim import scene
from cep_supervisor.adapters.sim.physics import Physics, PhysicsConfig


def physics(mu: float = 0.05, n: int = 1, **config) -> Physics:
    p = Physics(n, PhysicsConfig(**config))
    p.reset(np.arange(n), np.full(n, mu))
    return p


def drive(p: Physics, action, ticks: int) -> np.ndarray:
    """Apply one action for `ticks` ticks; the true TCP after each."""
    out = []
    for _ in range(ticks):
        p.step(np.tile(np.asarray(action, dtype=float), (p.n, 1)))
        out.append(p.tcp_true[0].copy())
    return np.array(out)


def test_the_scene_has_the_dimensions_of_spec_7():
    m = scene.build_model(tolerance=1e-3)
    peg = m.geom("peg")
    rails = [m.geom("base_rail_back"), m.geom("base_rail_front")]
    # slot 0.02 wide: the rails' inner faces are 0.01 either side of the slot's axis
    inner = sorted(abs(r.pos[0]) - r.size[0] for r in rails)
    np.testing.assert_allclose(inner, [0.01, 0.01], atol=1e-12)
    np.testing.assert_allclose(peg.size[0] * 2, 0.02 - 1e-3)  # the clearance is the tolerance
    np.testing.assert_allclose(rails[0].size[1] * 2, 0.2)  # base and slot 0.2 long along y
    top = rails[0].pos[2] + rails[0].size[2]
    np.testing.assert_allclose(top, 0.03)  # base 0.03 high, slot flush with its top
    np.testing.assert_allclose(rails[0].size[2] * 2, 0.01)  # slot 0.01 deep
    targets = {s: m.geom(f"target_{s}").pos[:2] for s in ("left", "right")}
    np.testing.assert_allclose(targets["left"], [0.55, 0.25])
    np.testing.assert_allclose(targets["right"], [0.55, -0.25])


def test_the_tcp_starts_at_rest_in_the_slot_and_holding_still_reads_exactly_still():
    p = physics()
    np.testing.assert_allclose(p.tcp[0, :2], scene.BASE_CENTRE, atol=1e-9)
    before = p.tcp.copy()
    for _ in range(50):
        p.step(np.zeros((1, 2)))
        assert np.array_equal(p.tcp, before)  # Velocity == 0.0 is reachable
    # below the deadband an action is no motion either
    for _ in range(20):
        p.step(np.array([[5e-5, -5e-5]]))
    assert np.array_equal(p.tcp, before)
    assert p.progress[0] == 0.0


def test_the_peg_leaves_the_slot_only_along_y():
    tolerance = 1e-3
    for dx in (0.0025, -0.0025):
        p = physics(tolerance=tolerance)
        path = drive(p, [dx, 0.0], 40)
        # the walls stop it (free, it would go 0.1 m): the clearance and MuJoCo's soft contact
        assert np.abs(path[:, 0] - scene.BASE_CENTRE[0]).max() < tolerance / 2 + 1.5e-3
        assert p.progress[0] == 0.0
    p = physics(tolerance=tolerance)
    path = drive(p, [0.0, -0.0025], 60)
    assert path[-1, 1] < -0.11  # slid out along y
    assert p.progress[0] == 1.0
    # clear of the slot, x is free
    path = drive(p, [-0.0025, 0.0], 20)
    assert scene.BASE_CENTRE[0] - path[-1, 0] > 0.03


def test_pushing_against_the_slot_wall_raises_the_contact_force():
    p = physics()
    drive(p, [0.0, 0.0], 5)
    resting = abs(p.force[0, 0])
    drive(p, [0.0025, 0.0], 2)
    light = abs(p.force[0, 0])
    drive(p, [0.0025, 0.0], 10)
    hard = abs(p.force[0, 0])
    assert resting < 1e-6 < light < hard
    assert p.force[0, 0] < 0  # the wall pushes back, towards -x
    # the peg's weight rests on the slot's floor: the preload of the controller
    assert p.force[0, 2] == pytest.approx(p.config.controller.preload, rel=0.05)


def test_friction_changes_the_force_needed_to_extract():
    forces = {}
    for mu in (0.0, 0.05, 0.1):
        p = physics(mu)
        fy = []
        for _ in range(30):
            p.step(np.array([[0.0, -0.002]]))
            fy.append(p.force[0, 1])
        forces[mu] = float(np.mean(fy[5:]))
    # friction opposes the motion (-y): the slot pushes the peg towards +y
    assert forces[0.0] == pytest.approx(0.0, abs=1e-6)
    assert 0 < forces[0.05] < forces[0.1]
    preload = PhysicsConfig().controller.preload
    assert forces[0.1] == pytest.approx(0.1 * preload, rel=0.1)  # Coulomb: mu times normal
    # pressing against a wall adds normal force, and so friction
    p = physics(0.1)
    drive(p, [0.0025, 0.0], 5)
    p.step(np.array([[0.0025, -0.002]]))
    p.step(np.array([[0.0025, -0.002]]))
    assert p.force[0, 1] > 2 * forces[0.1]


def test_friction_is_drawn_per_episode_from_the_spec_range():
    from cep_supervisor.adapters.sim.task import HriTask

    task = HriTask(16)
    rng = np.random.default_rng(3)
    seen = []
    for _ in range(5):
        task.reset(np.arange(16), rng)
        seen.append(task.physics.friction.copy())
    seen = np.concatenate(seen)
    assert seen.min() >= 0.0 and seen.max() <= 0.1
    assert len(np.unique(seen)) == len(seen)


def test_the_controller_limits_speed_and_does_not_wind_up():
    p = physics()
    path = drive(p, [0.0, 0.02], 30)  # asks for 2 m/s
    speed = np.abs(np.diff(path[:, 1]))
    assert speed.max() <= p.config.max_step * 1.3  # 0.25 m/s, plus the controller's lag
    # against a wall the setpoint stays within max_lead of the TCP: a bounded force
    p = physics()
    drive(p, [0.02, 0.0], 100)
    lead = p.setpoint[0, 0] - (p.tcp_true[0, 0] - p.start[0, 0])
    assert lead <= p.config.controller.max_lead + 1e-12
    stiffness = p.config.controller.stiffness
    assert abs(p.force[0, 0]) <= stiffness * p.config.controller.max_lead * 1.1


def test_batched_physics_equals_single_environments():
    mus = np.array([0.0, 0.03, 0.1])
    batch = Physics(3)
    batch.reset(np.arange(3), mus)
    singles = [physics(mu) for mu in mus]
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-0.003, 0.003, (3, 2))
        batch.step(a)
        for i, s in enumerate(singles):
            s.step(a[i : i + 1])
            np.testing.assert_array_equal(batch.tcp[i], s.tcp[0])
            np.testing.assert_array_equal(batch.force[i], s.force[0])
