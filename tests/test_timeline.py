"""The Rerun timeline, its views of a task's world, the shipped recordings and the demo."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
from zenoh_helpers import client, free_port, serve_command

from cep_supervisor import load_model
from cep_supervisor.adapters.sim.agent import situations_seen
from cep_supervisor.adapters.sim.recordings import RECORDINGS
from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.adapters.sim.worker import SCENARIOS
from cep_supervisor.cli import main
from cep_supervisor.service import protocol as P
from cep_supervisor.service.recording import (
    MODEL_METADATA,
    Recorder,
    decoded,
    message_counts,
    read_messages,
    read_metadata,
)
from cep_supervisor.service.replay import mcap_state_count, read_mcap, replay
from cep_supervisor.service.timeline import BackgroundTimeline, Timeline

RECORDINGS_DIR = Path(__file__).parent.parent / "recordings"
MODEL = load_model("hri_disassembly")


def rrd_rows(path: Path) -> dict[str, list[dict]]:
    """Every temporal row of an .rrd file, read back with Rerun's own reader, by entity."""
    out = defaultdict(list)
    for chunk in rrc.RrdReader(path).stream().collect().stream().to_chunks():
        if chunk.is_static:
            continue
        columns = chunk.to_record_batch().to_pydict()
        for i in range(chunk.num_rows):
            out[chunk.entity_path].append({k: v[i] for k, v in columns.items()})
    for rows in out.values():
        rows.sort(key=lambda r: r["step"])
    return out


def lanes(rows: dict[str, list[dict]]) -> dict[tuple[str, str], list[tuple[int, str]]]:
    """(element, name) -> [(step, "active" | "inactive")] of every interval lane."""
    out = {}
    for entity, entries in rows.items():
        parts = entity.strip("/").split("/")  # intervals/env<env>/ep<k>/<element>/<name>
        if parts[0] == "intervals":
            out[(parts[3], parts[4])] = [(r["step"], r["StateChange:state"][0]) for r in entries]
    return out


def test_interval_lanes_start_and_end_on_the_engines_events(tmp_path):
    source = RECORDINGS_DIR / "switch-side.mcap"
    rrd, events = tmp_path / "out.rrd", tmp_path / "events.jsonl"
    with open(events, "w") as ev:
        stats = replay(MODEL, source, None, events_out=ev, rrd=rrd)
    assert stats.rejected == 0
    expected = defaultdict(list)
    for line in events.read_text().splitlines():
        e = json.loads(line)
        if e["element"] in ("situation", "step") and e["kind"] in ("start", "end"):
            state = "active" if e["kind"] == "start" else "inactive"
            expected[(e["element"], e["name"])].append((e["step"], state))
    rows = rrd_rows(rrd)
    got = lanes(rows)
    assert got == dict(expected)
    # the side switch is there: Left then Right, the one ending where the other starts
    left, right = (
        got[("situation", "CooperativeHumanLeft")],
        got[("situation", "CooperativeHumanRight")],
    )
    assert left[0][1] == "active" and left[1][1] == "inactive"
    assert right[0] == (left[1][0], "active")
    # rewards, fired conditions, hints and the 3-D view are logged on the same ticks
    feedback = [json.loads(x) for x in _replay_lines(source)]
    rewarded = [fb["step"] for fb in feedback if fb["has_reward"]]
    assert [r["step"] for r in rows["/reward/env0/ep0"]] == rewarded
    hinted = [fb["step"] for fb in feedback if any(fb["hint"])]
    assert [r["step"] for r in rows["/hint/env0/ep0/dy"]] == hinted
    assert len(rows["/world/env0/ep0/tcp"]) == len(feedback)
    keypoints = rows["/world/env0/ep0/keypoints"][10]["Points3D:positions"]
    assert 10 <= len(keypoints) <= 17
    texts = [r["TextLog:text"][0] for r in rows["/events/env0/ep0"]]
    assert "start situation CooperativeHumanRight" in texts
    assert any(t.startswith("new observation Human") for t in texts)


def _replay_lines(source: Path) -> list[str]:
    import io

    buf = io.StringIO()
    replay(MODEL, source, buf)
    return buf.getvalue().splitlines()


@pytest.mark.parametrize("name", list(RECORDINGS))
def test_each_shipped_recording_replays_to_its_outcome(name):
    path = RECORDINGS_DIR / f"{name}.mcap"
    assert path.stat().st_size < 1024 * 1024
    recorded = read_metadata(path)[MODEL_METADATA]
    assert recorded["sha256"] == MODEL.sha256  # judged by the model shipped today
    feedback = [json.loads(x) for x in _replay_lines(path)]
    # replaying reproduces the recorded feedback exactly
    assert feedback == [fb for _, fb in decoded(path, "feedback")]
    last = feedback[-1]
    fired = {f["condition"] for fb in feedback for f in fb["fired"]}
    if name == "wrong-way":
        assert last["terminate"] == "failure"
        assert "Incorrect disassembly" in {f["condition"] for f in last["fired"]}
    else:
        assert last["terminate"] == "success"
        assert "Static" in fired and "TCP direction" in fired
        ending = "Correct disassembly" if name.startswith("collaborative") else "Reached"
        assert ending in {f["condition"] for f in last["fired"]}
    situations = {s for fb in feedback for s in fb["active"]["situations"]}
    if name == "switch-side":
        assert {"CooperativeHumanLeft", "CooperativeHumanRight"} <= situations


@pytest.mark.parametrize("name", list(RECORDINGS))
def test_the_replay_progress_total_of_a_recording_is_its_number_of_states(name):
    path = RECORDINGS_DIR / f"{name}.mcap"
    states = sum(1 for _ in read_mcap(path))
    assert mcap_state_count(path) == states
    assert states < sum(message_counts(path).values())  # feedback and events are not counted


def test_replay_takes_the_model_from_a_recording(capsys, tmp_path):
    out = tmp_path / "fb.jsonl"
    assert main(["replay", str(RECORDINGS_DIR / "collaborative-left.mcap"), "--out", str(out)]) == 0
    assert json.loads(out.read_text().splitlines()[-1])["terminate"] == "success"


def test_replay_reads_a_recording_made_under_another_prefix(tmp_path):
    source = RECORDINGS_DIR / "cooperative-right.mcap"
    moved = tmp_path / "robots.mcap"
    recorder = Recorder(moved)
    for name, data in read_metadata(source).items():
        recorder.add_metadata(name, data)
    for topic, t, payload in read_messages(source):
        recorder.write("robots" + topic[len("cep") :], payload, t)
    recorder.close()
    out, again = tmp_path / "cep.jsonl", tmp_path / "robots.jsonl"
    assert main(["replay", str(source), "--out", str(out), "-q"]) == 0
    assert main(["replay", str(moved), "--prefix", "robots", "--out", str(again), "-q"]) == 0
    assert again.read_text() == out.read_text() and out.read_text()


def test_the_daemon_draws_its_timeline_without_waiting_for_it(tmp_path):
    rrd = tmp_path / "daemon.rrd"
    port = free_port()
    cmd = serve_command("--id", "rr", "--log-level", "warning", "--rerun", str(rrd),
                        "--listen", f"tcp/127.0.0.1:{port}")  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        c = client(port)
        states = hri_episode("collaborative-right", env=5)
        feedback = [c.evaluate(s, timeout=10) for s in states]
        c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read().decode()
    rows = rrd_rows(rrd)
    rewarded = [fb["step"] for fb in feedback if fb["has_reward"]]
    assert [r["step"] for r in rows["/reward/env5/ep0"]] == rewarded
    got = lanes(rows)
    assert got[("situation", "CollaborativeHumanRight")][0][1] == "active"


def test_a_full_queue_drops_timeline_rows_rather_than_wait(tmp_path):
    class Slow(Timeline):
        def log(self, *a):
            time.sleep(0.05)
            super().log(*a)

    bg = BackgroundTimeline(Slow(MODEL, path=tmp_path / "slow.rrd"), max_queue=2)
    sample = P.parse_state(hri_episode("cooperative-left")[0])
    fb = {"has_reward": True, "reward": 1.0, "fired": [], "hint": [0, 0], "correction": [0, 0]}
    t0 = time.perf_counter()
    for _ in range(50):
        bg.submit(sample, fb, [])
    assert time.perf_counter() - t0 < 0.5  # the caller never waited for Rerun
    assert bg.dropped > 0
    bg.close()


def test_the_demo_runs_the_daemon_the_simulation_and_writes_both_files(tmp_path, capsys):
    assert main(["demo", "--episodes", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("cooperative-left", "collaborative-right", "switch-side", "switch-mode"):
        assert name in out
    assert "0 rejected" in out and "1 success" in out
    mcap, rrd = tmp_path / "demo.mcap", tmp_path / "demo.rrd"
    stats = replay(MODEL, mcap, None)
    assert stats.rejected == 0 and stats.terminations.get("success", 0) >= 6
    rows = rrd_rows(rrd)
    assert any(e.endswith("/situation/CooperativeHumanRight") for e in rows)
    assert np.all([len(v) > 0 for v in rows.values()])
    # each scenario's entities carry its name; the table names what its columns count
    assert "/reward/switch-side-0/ep0" in rows and "/reward/cooperative-left-0/ep0" in rows
    assert "mean episode length (ticks)" in out and "mean return" in out
    # the situations each scenario's episodes went through, read back from the recording
    seen = situations_seen(mcap, list(SCENARIOS))
    assert all(seen.values()) and all(name in out for names in seen.values() for name in names)
    switching = seen[list(SCENARIOS).index("switch-side")]  # the human changes sides
    assert {"CooperativeHumanLeft", "CooperativeHumanRight"} <= set(switching)


def test_a_model_without_a_view_is_drawn_from_its_fields(tmp_path):
    """The default view, from the model alone: a FUZZY observation's field as a point and its
    path, a field declared [K, 3] as K points (NaN rows left out); an unknown view is a clear
    error; the reference model's view is found by the name it gives."""
    from cep_supervisor import compile_model
    from cep_supervisor.adapters.sim.world_view import HriView
    from cep_supervisor.service.timeline import FieldsView, load_view

    model = compile_model(
        """
[model]
name = "arm"
[action]
names = ["u"]
[fields]
hand = [3]
cloud = [4, 3]
[observations.Hand]
fuzzy = "hand"
[steps.Move]
[situations.Always]
[[solutions]]
situation = "Always"
step = "Move"
"""
    )
    assert isinstance(load_view(None, model), FieldsView)
    assert isinstance(load_view(None, MODEL), HriView)  # [model] view = "hri-disassembly"
    with pytest.raises(ValueError, match="no timeline view 'nope'"):
        load_view("nope", model)
    rrd = tmp_path / "arm.rrd"
    timeline = Timeline(model, path=rrd)
    cloud = np.arange(12.0).reshape(4, 3)
    cloud[2] = np.nan
    for step in range(11):
        state = {"v": 1, "env": 0, "episode": 0, "step": step, "seq": step,
                 "fields": {"hand": [0.1 * step, 0.0, 0.5], "cloud": cloud.tolist()}}  # fmt: skip
        sample = P.parse_state(P.unpack(P.pack(state)))
        timeline.log(sample, {"has_reward": False, "fired": [], "hint": [0], "correction": [0]}, [])
    timeline.close()
    rows = rrd_rows(rrd)
    assert len(rows["/world/env0/ep0/hand"]) == 11
    assert [r["step"] for r in rows["/world/env0/ep0/hand_path"]] == [5, 10]
    assert len(rows["/world/env0/ep0/cloud"][0]["Points3D:positions"]) == 3
