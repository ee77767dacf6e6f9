"""What differs between training on the HRI simulation and on a user's own Gymnasium
environment, so that `train.py` keeps one loop for both: making the vector environments (for
training and for evaluation), and checking a user's environment against its model before
anything is trained. Both kinds of vector environment have the same info layout (hint,
correction, corrects, final_obs, final_info with the supervisor's verdict), and evaluation
counts the supervisor's verdicts on either (`adapters/sim/agent.run_episodes`). A user's own
code (the environment's module, the fields function) is found by `usercode.py`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np

from cep_supervisor.adapters.sim.env import HriDisassemblyVectorEnv
from cep_supervisor.engine.kernels import EvaluationError
from cep_supervisor.lang import Model, load_model

from .envcheck import check_action_space, check_fields, check_observation_space, sample_fields
from .run import Run
from .usercode import absolute_fields_ref, import_env_module, load_fields_function
from .wrapper import REWARDS, SupervisorVectorEnv


@dataclass
class HriEnvironments:
    """The built-in HRI disassembly simulation (adapters/sim)."""

    model: Model | str = "hri_disassembly"
    backend: str | None = None  # the in-process engine's executor (auto | numpy | compiled)
    label = "the HRI disassembly simulation"

    def make(self, n: int, supervisor=None, training: bool = True, corrective: bool = False):
        return HriDisassemblyVectorEnv(
            n,
            model=self.model,
            supervisor=supervisor,
            corrective=corrective,
            backend=self.backend,
        )

    def check(self) -> None:
        """The model compiles (a ModelError that lists its problems otherwise)."""
        if isinstance(self.model, str):
            self.model = load_model(self.model)


class GymEnvironments:
    """A Gymnasium environment by id, judged by a model, its fields from `info["fields"]` or
    a fields function. Training rewards with the supervisor's feedback (`reward="supervisor"`)
    or with the environment's own (`"env"`, the baseline); evaluation always ends episodes at
    the supervisor's verdict and counts it. `workdir`: where the run's modules were imported
    from (`usercode.py`)."""

    def __init__(self, env_id: str, model: Model | str, fields: str | None = None,
                 reward: str = "supervisor", workdir: str | None = None,
                 backend: str | None = None):  # fmt: skip
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; one of {', '.join(REWARDS)}")
        self.env_id = env_id
        self.model = load_model(model) if isinstance(model, str) else model
        self.fields_ref = fields
        import_env_module(env_id, workdir)
        self.fields = load_fields_function(fields, workdir) if fields else None
        self.reward = reward
        self.backend = backend
        self.label = env_id

    def make(self, n: int, supervisor=None, training: bool = True,
             corrective: bool = False) -> SupervisorVectorEnv:  # fmt: skip
        if supervisor is not None:
            raise ValueError(
                "a supervisor daemon over Zenoh judges the HRI simulation; a Gymnasium "
                "environment is judged by the engine in this process (no --supervisor zenoh)"
            )
        return SupervisorVectorEnv(
            self.env_id,
            n,
            self.model,
            fields=self.fields,
            reward=self.reward if training else "supervisor",
            corrective=corrective,
            backend=self.backend,
        )

    def check(self) -> None:
        """One environment made, reset and stepped once: its spaces and the fields of both
        samples against the model, and the engine evaluating them. A ValueError that says what
        is wrong and where, before anything is trained."""
        where = f"environment {self.env_id!r}"
        env = make_env(self.env_id)  # its module imported already
        try:
            check_observation_space(env.observation_space, where)
            check_action_space(self.model, env.action_space, where)
            from cep_supervisor.engine import Supervisor

            supervisor = Supervisor(self.model)
            obs, info = env.reset(seed=0)
            for tick, label in enumerate(("reset", "first step")):
                try:
                    fields = sample_fields(env, obs, info, self.fields)
                except ValueError as exc:
                    raise ValueError(f"{where}, at {label}: {exc}") from None
                except Exception as exc:
                    raise ValueError(
                        f"{where}, at {label}: the fields function {self.fields_ref!r} "
                        f"raised {exc!r}"
                    ) from None
                check_fields(self.model, fields, f"{where}, at {label}")
                try:
                    supervisor.step(
                        {k: v[None] for k, v in fields.items()}, [tick], [0], reset=[tick == 0]
                    )
                except EvaluationError as exc:
                    raise ValueError(
                        f"{where}, at {label}: the model ({self.model.source}) cannot evaluate "
                        f"the sample: {exc}"
                    ) from None
                if tick == 0:
                    mid = (env.action_space.low + env.action_space.high) / 2
                    obs, _, _, _, info = env.step(mid.astype(env.action_space.dtype))
        finally:
            env.close()


def make_env(env_id: str, workdir: str | None = None) -> gym.Env:
    """`gymnasium.make(env_id)`, the module of a `module:Id` found by `usercode.py`; its
    failures as one ValueError that names the id."""
    import_env_module(env_id, workdir)
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:  # no such id, version, or a missing dependency
        raise ValueError(f"environment {env_id!r}: {exc}") from None
    except ImportError as exc:
        raise ValueError(f"environment {env_id!r} needs a package not installed: {exc}") from None


def located(run):
    """A `train.Run` with what finds its own code again from any directory: the working
    directory its modules are imported from (`workdir`), a fields file's and a model file's
    absolute paths; a Gymnasium id and a module-form fields function stay as given."""
    if run.env is None:
        return run
    return replace(
        run,
        workdir=run.workdir or os.getcwd(),
        fields=absolute_fields_ref(run.fields),
        model=absolute_model_ref(run.model),
    )


def absolute_model_ref(ref: str | None) -> str | None:
    """A model reference with a file's path made absolute (a built-in name stays as given)."""
    return str(Path(ref).resolve()) if ref and Path(ref).is_file() else ref


def task_spaces(run) -> tuple[gym.Space, gym.Space]:
    """The observation and action spaces of a run's environment, which size its agent; made
    without its model or fields function, which `eval` may give anew."""
    if run.env is None:
        env = HriEnvironments(run.model or "hri_disassembly").make(1)
        try:
            return env.single_observation_space, env.single_action_space
        finally:
            env.close()
    env = make_env(run.env, run.workdir)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def environments_of(run) -> HriEnvironments | GymEnvironments:
    """The environments a `train.Run` trains and evaluates on."""
    if run.env is None:
        if run.reward != "supervisor":
            raise ValueError("--reward env is for a Gymnasium environment (--env GYM_ID)")
        if run.fields is not None:
            raise ValueError("--fields is for a Gymnasium environment (--env GYM_ID)")
        return HriEnvironments(run.model or "hri_disassembly", run.backend)
    if run.model is None:
        raise ValueError(f"environment {run.env!r}: give the model that judges it (--model)")
    return GymEnvironments(run.env, run.model, run.fields, run.reward, run.workdir, run.backend)


def spaces_of(env) -> tuple[int, int]:
    """(observation size, action size) of a vector environment."""
    return int(np.prod(env.single_observation_space.shape)), env.single_action_space.shape[0]


def own_task(env: str | None, model: str | None, fields: str | None, reward: str | None,
             kept=None, supervisor: str = "in-process") -> dict:  # fmt: skip
    """The task options a command was given (None: not given) as `train.Run` fields, checked
    against its model before anything is trained (ValueError, or the model's ModelError,
    saying what and where). A file they name is made absolute, for a checkpoint to find it
    again from any directory; `kept`, a checkpoint's Run, whose task the options not given
    keep."""
    # (workdir: the checkpoint's, where its own modules are found)
    given = {"env": env, "model": absolute_model_ref(model), "fields": absolute_fields_ref(fields),
             "reward": reward, "workdir": None}  # fmt: skip
    base = kept if kept is not None else Run()
    task = {k: getattr(base, k) if v is None else v for k, v in given.items()}
    if task["env"] is not None and supervisor != "in-process":
        raise ValueError("--supervisor zenoh judges the HRI simulation; a Gymnasium "
                         "environment (--env) is judged by the engine in this process")  # fmt: skip
    environments_of(Run(**task)).check()
    return task
