"""A user's own task on any Gymnasium environment: the vector environment that judges N samples
in one engine batch, the checks before training, train/eval on Reacher-v5 with the example
model, and Stable-Baselines3 storing the executed action (docs/your-own-task.md)."""

from __future__ import annotations

import csv
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from cep_supervisor import Supervisor, compile_model, load_model
from cep_supervisor.policies.envcheck import model_fields
from cep_supervisor.policies.environments import GymEnvironments, environments_of
from cep_supervisor.policies.train import Run, load, train
from cep_supervisor.policies.usercode import load_fields_function
from cep_supervisor.policies.wrapper import SupervisorVectorEnv, SupervisorWrapper

FIELDS = "cep_supervisor.models.examples.reacher_fields:fields"
MODEL = "examples/reacher"
MODEL_TEXT = load_model(MODEL).text


def reacher_fields():
    return load_fields_function(FIELDS)


class ReacherWithFields(gym.Wrapper):
    """Reacher-v5 that reports the example's fields in its info, as a user's own env would."""

    def __init__(self, **kwargs):
        super().__init__(gym.make("Reacher-v5", **kwargs))
        self._fields = reacher_fields()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "fields": self._fields(self.env, obs, info)}

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, {**info, "fields": self._fields(self.env, obs, info)}


if "test/ReacherWithFields-v0" not in gym.registry:
    gym.register("test/ReacherWithFields-v0", entry_point=ReacherWithFields, max_episode_steps=50)


def test_the_example_model_compiles_and_reads_the_fields_function_gives():
    model = load_model(MODEL)
    env = gym.make("Reacher-v5")
    obs, info = env.reset(seed=0)
    fields = reacher_fields()(env, obs, info)
    assert {k: np.shape(v) for k, v in fields.items()} == {
        k: tuple(v) for k, v in model_fields(model).items()
    }
    # a model without [fields]: the fields its properties read
    bare = compile_model(re.sub(r"\[fields\]\n(.+\n)+", "", MODEL_TEXT))
    assert bare.fields is None
    assert set(model_fields(bare)) == {"fingertip", "target", "joints", "joint_speed"}


def test_the_vector_env_judges_n_samples_in_one_batch_like_n_wrapped_envs(monkeypatch):
    """Three Reacher-v5 in one SupervisorVectorEnv give the rewards, verdicts and hints of three
    SupervisorWrapper(Reacher-v5) stepped with the same actions, with one engine tick per step
    for all three rows; a fields function reads each sample before its environment resets."""
    n = 3
    ticks = []
    original = Supervisor.step

    def count(self, fields, *args, **kwargs):
        ticks.append(len(next(iter(fields.values()))))
        return original(self, fields, *args, **kwargs)

    vec = SupervisorVectorEnv("Reacher-v5", n, MODEL, fields=reacher_fields(), corrective=True)
    singles = [SupervisorWrapper(gym.make("Reacher-v5"), MODEL, corrective=True,
                                 fields=reacher_fields()) for _ in range(n)]  # fmt: skip
    obs, _ = vec.reset(seed=7)
    for i, env in enumerate(singles):
        o, _ = env.reset(seed=7 + i)
        np.testing.assert_allclose(o, obs[i])
    rng = np.random.default_rng(0)
    monkeypatch.setattr(Supervisor, "step", count)
    verdicts, corrected = [], 0
    for _ in range(60):  # past the end of the first episodes (50 ticks at most)
        ticks.clear()
        action = rng.uniform(-0.3, 0.3, (n, 2))
        obs, reward, terminated, truncated, info = vec.step(action)
        done = terminated | truncated
        assert ticks[0] == n  # one batch of all rows first (then one of the rows reset)
        assert len(ticks) == (2 if done.any() else 1)
        corrected += int(info["action_corrected"].any(axis=1).sum())
        for i, env in enumerate(singles):
            o, r, term, trunc, inf = env.step(action[i].astype(np.float32))
            assert r == reward[i] and term == terminated[i] and (term or trunc) == done[i]
            np.testing.assert_allclose(inf["executed_action"], info["executed_action"][i])
            if done[i]:
                assert info["final_info"]["success"][i] == (inf["verdict"] == "success")
                np.testing.assert_allclose(o, info["final_obs"][i])
                verdicts.append(inf["verdict"])
                o, inf = env.reset()  # the same draw as the vector env's autoreset
            np.testing.assert_allclose(o, obs[i])
            np.testing.assert_array_equal(inf["hint"], info["hint"][i])
    assert len(verdicts) >= n and "failure" in verdicts
    assert corrected > 0  # corrections were executed
    vec.close()


def test_env_reward_baseline_keeps_the_environments_reward_and_ends(monkeypatch):
    """reward="env": the environment's own reward, episodes ending where the environment ends
    them (Reacher: 50 ticks), the supervisor's verdict kept in final_info."""
    vec = SupervisorVectorEnv("Reacher-v5", 2, MODEL, fields=reacher_fields(), reward="env")
    vec.reset(seed=3)
    lengths = []
    for tick in range(50):
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 2)))
        np.testing.assert_array_equal(reward, info["env_reward"])
        assert (reward < 0).all() and not terminated.any()
        if truncated.any():
            lengths.append(tick + 1)
            assert not info["final_info"]["success"].any()  # a still arm: "On time" failed
            assert info["final_info"]["failure"].all()
    assert lengths == [50]
    with pytest.raises(ValueError, match="unknown reward 'dense'"):
        SupervisorVectorEnv("Reacher-v5", 1, MODEL, fields=reacher_fields(), reward="dense")


def test_the_agent_is_rewarded_with_the_shaping_of_a_shaped_model():
    """examples/reacher_shaped is reacher.toml plus a potential: through SupervisorVectorEnv and
    SupervisorWrapper (the same actions and seeds) each reward is the unshaped model's plus
    info["shaping"], 0 on each episode's first tick, and the training loop reads that reward."""
    n, shaped, plain = 2, "examples/reacher_shaped", MODEL
    vec = {
        m: SupervisorVectorEnv("Reacher-v5", n, m, fields=reacher_fields()) for m in (shaped, plain)
    }
    single = SupervisorWrapper(gym.make("Reacher-v5"), shaped, fields=reacher_fields())
    for env in vec.values():
        env.reset(seed=4)
    _, info = single.reset(seed=4)
    assert "shaping" not in info or info["shaping"] == 0.0
    rng = np.random.default_rng(1)
    moved, ends = 0, 0
    for _ in range(55):  # past the end of the first episodes (50 ticks)
        action = rng.uniform(-1, 1, (n, 2))
        _, reward, terminated, truncated, info = vec[shaped].step(action)
        _, base, *_ = vec[plain].step(action)
        np.testing.assert_allclose(reward, base + info["shaping"], atol=1e-12)
        moved += int((info["shaping"] != 0).sum())
        _, r, term, trunc, inf = single.step(action[0].astype(np.float32))
        assert r == reward[0] and inf["shaping"] == info["shaping"][0]
        if term or trunc:
            ends += 1
            single.reset()
    assert moved > 50 and ends >= 1
    assert "shaping" not in vec[plain].step(np.zeros((n, 2)))[4]
    for env in vec.values():
        env.close()


def test_train_refuses_an_agent_whose_discount_is_not_the_models(tmp_path):
    run = Run(agent="sac", feedback="evaluative", steps=8, envs=1, out=str(tmp_path / "run"),
              env="Reacher-v5", model="examples/reacher_shaped", fields=FIELDS,
              overrides={"gamma": "0.9"})  # fmt: skip
    with pytest.raises(ValueError, match="assumes gamma = 0.99, the agent discounts with 0.9"):
        train(run)


@pytest.mark.parametrize("change, env_id, fields, message", [
    (None, "NoSuchEnv-v3", FIELDS, "environment 'NoSuchEnv-v3': .*doesn't exist"),
    (None, "Reacher-v5", None, "at reset: the environment gave no info\\['fields'\\]"),
    (None, "Pusher-v5", FIELDS, "the action space has 7 components, the model's \\[action\\] "
                                "names 2 \\(shoulder, elbow\\)"),
    (("high = [1.0, 1.0]", "high = [1.0, 2.5]"), "Reacher-v5", FIELDS,
     "bounds of 'elbow' are \\[-1, 2.5\\], outside the environment's \\[-1, 1\\].*set \\[action\\] "
     "low = \\[-1, -1\\], high = \\[1, 1\\]"),
    (("joints = [2]", "joints = [3]"), "Reacher-v5", FIELDS,
     "at reset: field 'joints' has shape \\[2\\], the model .* declares \\[3\\]"),
    (("target = [3]", "goal = [3]"), "Reacher-v5", FIELDS, None),  # an unknown field: the model
    (None, "Reacher-v5", "no_such_module:fields", "no module 'no_such_module' in .* run from "
                                                  "the directory that holds no_such_module.py"),
    (None, "Reacher-v5", "cep_supervisor.models.examples.reacher_fields:nope", "no function"),
    (None, "Reacher-v5", "fields", "expected MODULE:FUNCTION"),
])  # fmt: skip
def test_a_bad_environment_is_a_clear_error_before_training(tmp_path, change, env_id, fields,
                                                            message):  # fmt: skip
    model = tmp_path / "model.toml"
    text = MODEL_TEXT if change is None else MODEL_TEXT.replace(*change)
    model.write_text(text)
    if message is None:  # the model itself does not compile: the model says where
        from cep_supervisor import ModelError

        with pytest.raises(ModelError, match="unknown field 'target'"):
            environments_of(Run(env=env_id, model=str(model), fields=fields))
        return
    with pytest.raises(ValueError, match=message):
        environments_of(Run(env=env_id, model=str(model), fields=fields)).check()
    run = Run(env=env_id, model=str(model), fields=fields, steps=8, out=str(tmp_path / "run"))
    with pytest.raises(ValueError, match=message):
        train(run)
    assert not (tmp_path / "run").exists()  # nothing trained, nothing written


def test_the_mismatches_the_page_shows_are_the_messages_given(tmp_path, monkeypatch):
    """docs/your-own-task.md's example messages, each line the check's message for its case
    (`...` standing for any text)."""
    page = (Path(__file__).parents[1] / "docs" / "your-own-task.md").read_text()
    shown = re.search(r"```text\n(error: environment .*?)```", page, re.S)[1].splitlines()
    monkeypatch.chdir(tmp_path)
    for name, change in (("model.toml", ("high = [1.0, 1.0]", "high = [1.0, 2.5]")),
                         ("joints.toml", ("joints = [2]", "joints = [3]"))):  # fmt: skip
        Path(name).write_text(MODEL_TEXT.replace(*change))
    cases = [("Pusher-v5", MODEL, FIELDS), ("Reacher-v5", "model.toml", FIELDS),
             ("Reacher-v5", MODEL, None), ("Reacher-v5", "hri_disassembly", FIELDS),
             ("Reacher-v5", "joints.toml", FIELDS), ("NoSuch-v0", MODEL, FIELDS)]  # fmt: skip
    given = []
    for env_id, model, fields in cases:
        with pytest.raises(ValueError) as exc:
            environments_of(Run(env=env_id, model=model, fields=fields)).check()
        given.append(f"error: {exc.value}".replace("joints.toml", "model.toml"))
    assert len(shown) == len(given)
    for want, got in zip(shown, given, strict=True):
        pattern = ".*".join(re.escape(part) for part in want.split("..."))
        assert re.fullmatch(pattern, got), f"the page shows\n{want}\nthe check says\n{got}"


def test_a_fields_function_from_a_file_and_its_mistakes(tmp_path):
    good = tmp_path / "my_fields.py"
    good.write_text(
        "from cep_supervisor.models.examples.reacher_fields import fields\n"
        "def listed(env, obs, info):\n    return [1, 2]\n"
        "def words(env, obs, info):\n    return {**fields(env, obs, info), 'joints': 'two'}\n"
        "def raises(env, obs, info):\n    raise RuntimeError('no arm')\n"
    )
    GymEnvironments("Reacher-v5", MODEL, f"{good}:fields").check()
    for name, message in (("listed", "returned a list, not a mapping"),
                          ("words", "field 'joints' is 'two', not a number"),
                          ("raises", "raised RuntimeError\\('no arm'\\)")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            GymEnvironments("Reacher-v5", MODEL, f"{good}:{name}").check()
    with pytest.raises(ValueError, match="no such file"):
        load_fields_function(f"{tmp_path / 'missing.py'}:fields")


@pytest.mark.parametrize("fields", [FIELDS, None], ids=["fields-function", "info-fields"])
def test_train_and_eval_on_a_gymnasium_env(tmp_path, capsys, fields):
    from cep_supervisor.cli import main

    env_id = "Reacher-v5" if fields else "test/ReacherWithFields-v0"
    out = tmp_path / "run"
    argv = ["train", "--env", env_id, "--model", MODEL, "--agent", "sac",
            "--feedback", "corrective", "--steps", "1100", "--envs", "2", "--eval-every", "1100",
            "--eval-episodes", "2", "--out", str(out), "-q"]  # fmt: skip
    assert main(argv + (["--fields", fields] if fields else [])) == 0
    assert "of 2 evaluation episodes at the end" in capsys.readouterr().out
    with open(out / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["corrected"]) > 0  # the supervisor's corrections were executed
    agent, run, _ = load(out / "best.pt")
    assert (run.env, run.fields, run.reward) == (env_id, fields, "supervisor")
    assert Path(run.model).is_absolute() is False  # a built-in name stays a name
    assert main(["eval", str(out / "best.pt"), "--episodes", "3", "--envs", "3"]) == 0
    assert "over 3 episodes" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="action space has 7 components, the model's"):
        main(["eval", str(out / "best.pt"), "--env", "Pusher-v5"])


def test_the_env_reward_baseline_through_the_command_line(tmp_path, capsys):
    from cep_supervisor.cli import main

    out = tmp_path / "run"
    argv = ["train", "--env", "Reacher-v5", "--model", MODEL, "--fields", FIELDS, "--reward",
            "env", "--feedback", "evaluative", "--steps", "1100", "--envs", "2", "--eval-every",
            "1100", "--eval-episodes", "2", "--out", str(out), "-q"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    _, run, _ = load(out / "last.pt")
    assert run.reward == "env"
    with pytest.raises(SystemExit, match="--reward env is for a Gymnasium environment"):
        main(["train", "--reward", "env", "--out", str(tmp_path / "hri")])
    # a daemon over Zenoh judges the HRI simulation only: refused before anything is reached
    with pytest.raises(SystemExit, match="--supervisor zenoh judges the HRI simulation"):
        main(["train", "--env", "Reacher-v5", "--model", MODEL, "--fields", FIELDS,
              "--supervisor", "zenoh", "--out", str(tmp_path / "remote")])  # fmt: skip
    assert not (tmp_path / "remote").exists()


# ------------------------------------------------- the user's own code, from another directory
#: the command as its console script runs it: `-P` keeps the working directory off the import
#: path, as `cep-supervisor` (a script in the venv's bin/) has it
COMMAND = [sys.executable, "-P", "-m", "cep_supervisor.cli"]
#: a module of the user's that registers an environment (Reacher-v5's class under its own id)
REGISTERS = (
    "import gymnasium\n"
    'gymnasium.register("Waypoints-v0", entry_point="gymnasium.envs.mujoco.reacher_v5:ReacherEnv",'
    " max_episode_steps=50)\n"
)
FIELDS_MODULE = "from cep_supervisor.models.examples.reacher_fields import fields  # noqa: F401\n"
TINY_RUN = ["--model", MODEL, "--steps", "8", "--envs", "1", "--eval-every", "8",
            "--eval-episodes", "1", "-q", "--out", "run"]  # fmt: skip


def command(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`cep-supervisor ARGS` in `cwd`, stdout and stderr together."""
    return subprocess.run([*COMMAND, *args], cwd=cwd, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=300)  # fmt: skip


def error_of(args: list[str], cwd: Path, monkeypatch) -> str:
    """The one line `cep-supervisor ARGS` run in `cwd` exits with (in this process, its import
    path given back afterwards)."""
    from cep_supervisor.cli import main

    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "path", list(sys.path))
    with pytest.raises(SystemExit) as exc:
        main(args)
    message = str(exc.value.code)
    assert message.startswith("error: ") and "\n" not in message, message
    return message


def test_eval_finds_a_module_form_fields_function_from_another_directory(tmp_path, monkeypatch,
                                                                        capsys):  # fmt: skip
    """A run trained with `--fields MODULE:FUNCTION`, MODULE in the working directory, is
    evaluated from another directory; when the module has moved, eval says what to do in one
    line, and `--fields path/file.py:FUNCTION` takes the checkpoint's place."""
    task = tmp_path / "pusher"
    task.mkdir()
    (task / "pusher_fields.py").write_text(FIELDS_MODULE)
    done = command("train", "--env", "Reacher-v5", "--fields", "pusher_fields:fields",
                   *TINY_RUN, cwd=task)  # fmt: skip
    assert done.returncode == 0, done.stdout
    checkpoint = str(task / "run" / "last.pt")
    evaluation = ["eval", checkpoint, "--episodes", "1", "--envs", "1"]
    done = command(*evaluation, cwd=tmp_path)
    assert done.returncode == 0 and "success" in done.stdout, done.stdout
    (task / "pusher_fields.py").rename(task / "moved_fields.py")
    message = error_of(evaluation, tmp_path, monkeypatch)
    assert f"no module 'pusher_fields' in {tmp_path} or {task}" in message
    assert "give its file (--fields path/to/pusher_fields.py:fields)" in message
    from cep_supervisor.cli import main

    assert main([*evaluation, "--fields", "pusher/moved_fields.py:fields"]) == 0
    assert "success" in capsys.readouterr().out


def test_train_imports_the_environments_module_from_the_working_directory(tmp_path, monkeypatch):
    """`--env MODULE:ID` with MODULE in the working directory and the fields function in its
    file form there too: trained, then evaluated from another directory; a module that is
    nowhere is one line that says what to do."""
    task = tmp_path / "waypoints"
    task.mkdir()
    (task / "waypoints_env.py").write_text(REGISTERS)
    (task / "waypoints_fields.py").write_text(FIELDS_MODULE)
    own = ["--env", "waypoints_env:Waypoints-v0", "--fields", "waypoints_fields.py:fields"]
    done = command("train", *own, *TINY_RUN, cwd=task)
    assert done.returncode == 0, done.stdout
    _, run, _ = load(task / "run" / "last.pt")
    assert run.env == "waypoints_env:Waypoints-v0"  # as given, and where it was found
    assert (run.fields, run.workdir) == (f"{task / 'waypoints_fields.py'}:fields", str(task))
    done = command("eval", str(task / "run" / "last.pt"), "--episodes", "1", "--envs", "1",
                   cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0 and "success" in done.stdout, done.stdout
    message = error_of(["train", "--env", "nowhere_env:Waypoints-v0", *TINY_RUN], task,
                       monkeypatch)  # fmt: skip
    assert message == (
        f"error: environment 'nowhere_env:Waypoints-v0': no module 'nowhere_env' in {task} nor "
        "among the installed packages: run from the directory that holds nowhere_env.py, or "
        "install the package that has it"
    )


def test_evals_environment_options_say_the_checkpoints_is_the_default():
    from cep_supervisor.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    for name, default in (("eval", "the checkpoint's"), ("train", "the HRI simulation")):
        (env,) = [a for a in commands[name]._actions if a.dest == "env"]
        assert env.help.endswith(f"(default: {default})"), env.help
        assert "MODULE:ID" in env.help


# ------------------------------------------------------------------------- Stable-Baselines3
def sb3_run(buffer_class, steps=300):
    """SB3's SAC on SupervisorWrapper(Reacher-v5, corrective=True); what its policy proposed
    and what was executed at each step (a wrapper between SB3 and the supervisor records the
    action SB3 gives and the info's executed action), and its replay buffer."""
    sb3 = pytest.importorskip("stable_baselines3")

    class Record(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.proposed, self.executed = [], []

        def step(self, action):
            out = self.env.step(action)
            self.proposed.append(np.array(action, dtype=np.float64))
            self.executed.append(out[4]["executed_action"])
            return out

    env = Record(SupervisorWrapper(gym.make("Reacher-v5"), MODEL, corrective=True,
                                   fields=reacher_fields()))  # fmt: skip
    kwargs = {} if buffer_class is None else {"replay_buffer_class": buffer_class}
    model = sb3.SAC("MlpPolicy", env, learning_starts=100, batch_size=64, seed=0,
                    policy_kwargs={"net_arch": [32, 32]}, **kwargs)  # fmt: skip
    model.learn(steps)
    stored = model.replay_buffer.actions[:steps, 0].astype(np.float64)
    return np.array(env.proposed), np.array(env.executed), stored


def test_sb3_stores_the_executed_action_where_a_correction_replaced_one():
    from cep_supervisor.policies.sb3 import ExecutedActionReplayBuffer

    proposed, executed, stored = sb3_run(ExecutedActionReplayBuffer)
    replaced = ~np.isclose(proposed, executed)  # the components a correction replaced
    assert replaced.sum() > 20  # corrections were executed, after the warm-up too
    assert replaced[100:].any()
    np.testing.assert_allclose(stored, executed, atol=1e-6)  # Reacher's bounds are +-1
    assert not np.isclose(stored[replaced], proposed[replaced]).any()
    # SB3's own buffer stores what the policy proposed: the executed action is lost there
    proposed, executed, stored = sb3_run(None)
    replaced = ~np.isclose(proposed, executed)
    assert replaced.any()
    np.testing.assert_allclose(stored, proposed, atol=1e-6)
    assert not np.isclose(stored[replaced], executed[replaced]).any()
