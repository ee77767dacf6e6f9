"""A daemon killed without warning (`kill -9`) and started again, over real Zenoh on loopback
in separate processes (docs/protocol.md, "Order, seq and episodes", and docs/deployment.md,
"Snapshots and --resume")."""

from __future__ import annotations

import time

from zenoh_helpers import client, daemon, free_port

from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service.client import SupervisorTimeout


def evaluated(c, state: dict, seconds: float = 30.0) -> dict:
    """The lock-step answer, asked again while the client's session reconnects."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            return c.evaluate(state, timeout=1.0)
        except SupervisorTimeout:
            assert time.monotonic() < deadline, "no daemon answered"


def test_a_daemon_started_again_without_its_state_says_restarted():
    """Without --resume, the new daemon holds nothing of the episode under way: its first
    answer for the environment says `restarted` (and the status counts it); the next ones,
    and those of an environment that starts its episode afresh, do not."""
    port = free_port()
    ongoing = hri_episode("cooperative-left", env=7)
    fresh = hri_episode("cooperative-right", env=8)
    with daemon(port=port) as (proc, _), client(port) as c:
        for m in ongoing[:5]:
            assert "restarted" not in evaluated(c, m)
        proc.kill()  # no goodbye
        proc.wait()
        with daemon(port=port):
            c.wait_for_supervisor(timeout=20)
            first = evaluated(c, ongoing[5])
            assert first["restarted"] is True and first["seq"] == ongoing[5]["seq"]
            assert "restarted" not in evaluated(c, ongoing[6])
            assert "restarted" not in evaluated(c, fresh[0])
            (status,) = c.status(timeout=5)
            assert status["restarted"] == 1
