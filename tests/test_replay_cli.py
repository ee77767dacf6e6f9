"""`cep-supervisor replay`, `check` and `demo` as a user runs them."""

import json
import subprocess
import sys

import pytest

from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.cli import example_streams, main
from cep_supervisor.service import protocol as P


def write_jsonl(path, messages, extra_lines=()):
    with open(path, "w") as fh:
        for i, m in enumerate(messages):
            fh.write(json.dumps(m) + "\n")
            for at, line in extra_lines:
                if at == i:
                    fh.write(line + "\n")
    return path


def cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "cep_supervisor.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_replay_writes_one_feedback_per_sample(tmp_path):
    src = write_jsonl(tmp_path / "in.jsonl", hri_episode("collaborative-left"))
    out = tmp_path / "fb.jsonl"
    proc = cli("replay", "--model", "hri_disassembly", str(src), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 41
    assert set(lines[0]) == {
        "v",
        "env",
        "episode",
        "step",
        "seq",
        "reward",
        "has_reward",
        "terminate",
        "hint",
        "correction",
        "corrected",  # an extension of the feedback map: which components a correction sets
        "fired",
        "active",
    }
    assert [fb["seq"] for fb in lines] == list(range(41))
    assert lines[-1]["terminate"] == "success" and lines[-1]["reward"] == 20.0
    assert "41 lines (41 states): 41 answered, 0 rejected" in proc.stderr


def test_replay_reports_malformed_lines_and_goes_on(tmp_path):
    msgs = hri_episode("collaborative-left")
    bad = dict(msgs[3], seq=3, step="three")
    src = write_jsonl(
        tmp_path / "in.jsonl",
        msgs,
        extra_lines=[
            (1, "{not json"),
            (2, json.dumps([1, 2])),
            (2, json.dumps(bad)),
            (4, json.dumps({**msgs[4], "v": 2})),
            (5, json.dumps(msgs[5])),
        ],
    )  # a repeat of seq 5
    out = tmp_path / "fb.jsonl"
    proc = cli("replay", "--model", "hri_disassembly", str(src), "--out", str(out))
    assert proc.returncode == 3  # some input was rejected
    err = proc.stderr
    assert "line 3: error: not_json" in err
    assert "line 5: error: not_a_map" in err
    assert "line 6 (seq 3): error: bad_type: field 'step' must be an integer" in err
    assert "line 9 (seq 4): error: bad_version" in err
    assert "line 11 (seq 5): error: seq_repeat" in err
    assert len(out.read_text().splitlines()) == 41  # every good sample answered
    # every line counted: 46 lines, 42 of them states (1 a repeat), 4 no state at all
    assert "46 lines (42 states): 41 answered, 5 rejected" in err
    reported = [
        int(line.split()[1].rstrip(":")) for line in err.splitlines() if line.startswith("line ")
    ]
    assert reported == sorted(reported) == [3, 5, 6, 9, 11]  # in line order


def test_replay_reports_seq_gaps_but_keeps_the_sample(tmp_path):
    msgs = hri_episode("collaborative-left")
    del msgs[10]
    src = write_jsonl(tmp_path / "in.jsonl", msgs)
    out = tmp_path / "fb.jsonl"
    proc = cli("replay", "--model", "hri_disassembly", str(src), "--out", str(out))
    assert "warning: seq_gap: seq jumped from 9 to 11" in proc.stderr
    assert len(out.read_text().splitlines()) == 40


def test_replay_interleaved_environments_match_separate_runs(tmp_path):
    a = hri_episode("cooperative-left", env=0)
    b = hri_episode("collaborative-right", env=1)
    merged = [m for pair in zip(a, b, strict=False) for m in pair] + a[len(b) :]
    src = write_jsonl(tmp_path / "both.jsonl", merged)
    out = tmp_path / "fb.jsonl"
    assert main(["replay", "-q", "--model", "hri_disassembly", str(src), "--out", str(out)]) == 0
    got = [json.loads(line) for line in out.read_text().splitlines()]
    for env, msgs in ((0, a), (1, b)):
        single = tmp_path / f"single{env}.jsonl"
        write_jsonl(single, msgs)
        assert (
            main(
                [
                    "replay",
                    "-q",
                    "--model",
                    "hri_disassembly",
                    str(single),
                    "--out",
                    str(tmp_path / f"fb{env}.jsonl"),
                ]
            )
            == 0
        )
        want = [json.loads(line) for line in (tmp_path / f"fb{env}.jsonl").read_text().splitlines()]
        assert [fb for fb in got if fb["env"] == env] == want


def test_replay_events_file(tmp_path):
    src = write_jsonl(tmp_path / "in.jsonl", hri_episode("collaborative-left"))
    events = tmp_path / "ev.jsonl"
    assert (
        main(["replay", "-q", "--model", "hri_disassembly", str(src), "--events", str(events)]) == 0
    )
    evs = [json.loads(line) for line in events.read_text().splitlines()]
    starts = [(e["name"], e["step"]) for e in evs if e["kind"] == "start"]
    assert starts == [
        ("HumanBehindRobot", 0),
        ("Wait", 0),
        ("CollaborativeHumanLeft", 20),
        ("Extract", 20),
    ]


def test_replay_accepts_a_model_path(tmp_path):
    from cep_supervisor.lang import resolve_model_path

    src = write_jsonl(tmp_path / "in.jsonl", hri_episode("wrong-way"))
    path = str(resolve_model_path("hri_disassembly"))
    assert main(["replay", "-q", "--model", path, str(src), "--out", str(tmp_path / "o")]) == 0


def test_check_prints_a_summary():
    proc = cli("check", "hri_disassembly")
    assert proc.returncode == 0
    assert "7 solutions" in proc.stdout and "25 conditions" in proc.stdout


def test_check_prints_errors_with_positions(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[model]\nname = "x"\n[action]\nnames = ["u"]\n[steps.S]\ngeneral = "a.B >"\n')
    proc = cli("check", str(bad))
    assert proc.returncode == 1
    assert f"{bad}:6:17: error: syntax error: unexpected the end of the text" in proc.stderr


def test_bundled_examples_replay(tmp_path):
    assert {p.stem for p in example_streams()} >= {"cooperative-left", "switch-side"}
    for path in example_streams():
        out = tmp_path / f"{path.stem}.jsonl"
        assert main(["replay", "--model", "hri_disassembly", str(path), "--out", str(out)]) == 0
        verdicts = [json.loads(line)["terminate"] for line in out.read_text().splitlines()]
        assert verdicts[-1] == ("failure" if path.stem == "wrong-way" else "success")


def test_protocol_errors_name_the_field():
    base = hri_episode("collaborative-left")[0]
    cases = [
        ({**base, "episode": None}, P.MISSING_FIELD, "episode"),
        ({**base, "seq": float("nan")}, P.NON_FINITE, "seq"),
        ({**base, "t": float("inf")}, P.NON_FINITE, "'t'"),
        ({**base, "fields": {"tcp": "up"}}, P.BAD_TYPE, "fields.tcp"),
        ({**base, "fields": {"tcp": [[1, 2], [3]]}}, P.BAD_SHAPE, "fields.tcp"),
        ({**base, "reset": "yes"}, P.BAD_TYPE, "reset"),
        ({k: v for k, v in base.items() if k != "env"}, P.MISSING_FIELD, "env"),
    ]
    for msg, code, word in cases:
        with pytest.raises(P.ProtocolError) as exc:
            P.parse_state(msg)
        assert exc.value.code == code and word in exc.value.detail


@pytest.mark.parametrize("payload", [b"\xc1\x00", b"\x91" * 5000 + b"\x01", b"\x92\x01"])
def test_a_payload_that_is_not_msgpack_says_what_is_wrong(payload):
    with pytest.raises(P.ProtocolError) as err:
        P.unpack(payload)
    assert err.value.code == P.NOT_MSGPACK
    said = err.value.detail.partition("payload is not msgpack:")[2].strip()
    assert len(said) > 5, f"the detail says nothing: {err.value.detail!r}"


def test_binary_array_form_decodes():
    import numpy as np

    arr = np.arange(6, dtype="<f4").reshape(2, 3)
    value = {"dtype": "<f4", "shape": [2, 3], "data": arr.tobytes()}
    out = P.decode_array(value, "x", P.Limits())
    assert out.dtype == np.float64 and out.tolist() == arr.tolist()
    with pytest.raises(P.ProtocolError, match="bad_shape"):
        P.decode_array({**value, "shape": [4, 3]}, "x", P.Limits())
    for bad in ({"shape": [-2, -3]}, {"shape": ["two", 3]}, {"dtype": "<c16"}, {"data": "x"}):
        with pytest.raises(P.ProtocolError, match="bad_type"):
            P.decode_array({**value, **bad}, "x", P.Limits())
    msg = P.unpack(P.pack({"a": value}))
    assert msg["a"]["data"] == arr.tobytes()
    with pytest.raises(P.ProtocolError, match="not_msgpack"):
        P.unpack(b"\xc1")


def test_bundled_examples_are_the_scripted_episodes(tmp_path):
    """The shipped example streams are what `python -m cep_supervisor.adapters.sim.scripted`
    writes."""
    from cep_supervisor.adapters.sim.scripted import write_examples

    fresh = {p.name: p.read_text() for p in write_examples(tmp_path)}
    shipped = {p.name: p.read_text() for p in example_streams()}
    assert fresh == shipped


@pytest.mark.parametrize(
    "args, says",
    [
        (["sim", "--scenario", "nosuch", "--episodes", "1"], "no scenario 'nosuch'; one of"),
        (["sim", "--envs", "0"], "--envs: must be at least 1, got 0"),
        (["train", "--envs", "0"], "--envs: must be at least 1, got 0"),
        (["eval", "nosuch.pt"], "cannot read the checkpoint"),
        (["serve", "--model", "hri_disassembly", "--record", "/no/such/dir/x.mcap"],
         "No such file or directory"),
        (["serve", "--model", "hri_disassembly", "--cfg", "nonsense"],
         "cannot start the Zenoh session"),
    ],
)  # fmt: skip
def test_a_command_line_mistake_is_an_error_message_not_a_traceback(args, says, capsys):
    try:
        code = main(args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    assert says in capsys.readouterr().err


def test_realtime_replay_keeps_each_environments_clock_across_episodes():
    """`--realtime` paces by the samples' own time, which restarts with every episode: the
    second episode is due after the first, not at once (and an MCAP message by its log time)."""
    from cep_supervisor.service.replay import Pace

    pace = Pace(dt=0.01)
    first = [P.parse_state(m) for m in hri_episode("cooperative-left", env=0)]
    second = [P.parse_state(dict(m, episode=1)) for m in hri_episode("wrong-way", env=0)]
    other = [P.parse_state(m) for m in hri_episode("switch-side", env=1)]
    due = [pace.due(s, None) for s in first + second]
    assert due == sorted(due) and len(set(due)) == len(due)  # strictly later, sample by sample
    base = first[-1].t + 0.01  # the second episode's clock starts a tick after the first ends
    assert due[len(first)] == pytest.approx(base + second[0].t)
    assert due[-1] == pytest.approx(base + second[-1].t)
    assert pace.due(other[3], None) == other[3].t  # a clock of its own
    # a t that goes on counting across episodes (or a reset) is the clock itself
    raw = hri_episode("cooperative-left", env=0)[0]
    pace = Pace(dt=0.1)
    going_on = [(0, 0.0, False), (0, 0.1, False), (1, 0.2, True), (1, 0.3, False), (2, 0.4, True)]
    assert [pace.due(P.parse_state(dict(raw, episode=e, t=t, reset=r)), None)
            for e, t, r in going_on] == [0.0, 0.1, 0.2, 0.3, 0.4]  # fmt: skip
    pace = Pace(dt=0.1)  # episodes that begin at a negative t
    starts = [(0, -0.1), (0, 0.0), (1, -0.1), (1, 0.0)]
    due = [pace.due(P.parse_state(dict(raw, episode=e, t=t)), None) for e, t in starts]
    assert due == pytest.approx([-0.1, 0.0, 0.1, 0.2])


def test_realtime_replay_waits_for_each_sample_in_turn(tmp_path, monkeypatch):
    """replay(realtime=True) end to end on a clock of the test's own: it sleeps until each
    sample is due (the recording's span in all), and answers exactly as a fast replay."""
    import io

    from cep_supervisor import load_model
    from cep_supervisor.service import replay as R

    now = [0.0]
    monkeypatch.setattr(R.time, "perf_counter", lambda: now[0])
    monkeypatch.setattr(R.time, "sleep", lambda s: now.__setitem__(0, now[0] + s))
    episodes = [hri_episode("cooperative-left", env=0),
                [dict(m, episode=1) for m in hri_episode("wrong-way", env=0)]]  # fmt: skip
    path = write_jsonl(tmp_path / "two.jsonl", episodes[0] + episodes[1])
    paced, fast = io.StringIO(), io.StringIO()
    R.replay(load_model("hri_disassembly"), path, paced, realtime=True)
    span = episodes[0][-1]["t"] + 0.01 + episodes[1][-1]["t"]
    assert now[0] == pytest.approx(span)
    R.replay(load_model("hri_disassembly"), path, fast)
    assert paced.getvalue() == fast.getvalue()


def test_a_jsonl_replay_counts_its_lines_ahead_for_the_progress_bar(tmp_path):
    """The progress bar's total of a JSON Lines replay: its lines that are not blank, as
    replay reads them (none where the file cannot be read)."""
    from cep_supervisor.service.replay import jsonl_state_count

    source = tmp_path / "states.jsonl"
    lines = [json.dumps(m) for m in hri_episode("cooperative-left", env=0)[:5]]
    source.write_text("\n".join(lines[:2]) + "\n\n   \n" + "\n".join(lines[2:]) + "\n")
    assert jsonl_state_count(source) == 5
    assert main(["replay", "--model", "hri_disassembly", str(source), "--quiet",
                 "--out", str(tmp_path / "fb.jsonl")]) == 0  # fmt: skip
    assert len((tmp_path / "fb.jsonl").read_text().splitlines()) == 5
    assert jsonl_state_count(tmp_path / "missing.jsonl") is None
