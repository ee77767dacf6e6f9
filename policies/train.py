"""Train SAC, DDPG or PPO with the supervisor in the loop, on the HRI environment or on a
user's own Gymnasium environment (`Run.env`; `environments.py` makes either), evaluate,
checkpoint, and log the learning curve (`cep-supervisor train`, `cep-supervisor eval`).

The environment judges and returns the corrective feedback for the next action; this loop
decides what to do with it (`modes.Feedback`): execute the correction or not, store the
executed action, feed the hints to the actor. Evaluation runs the deterministic policy alone
(no correction executed) on environments of its own, and counts the supervisor's verdicts.
"""

from __future__ import annotations

import csv
import json
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from cep_supervisor.adapters.sim.agent import run_episodes

from .buffer import ReplayBuffer
from .ddpg import DDPG
from .envcheck import check_discount
from .environments import environments_of, located, spaces_of, task_spaces
from .modes import MODES, Feedback
from .ppo import PPO
from .presets import ACTION_RANGES, EVAL_SEEDS, PRESETS
from .run import Run
from .sac import SAC

AGENTS = {"sac": SAC, "ddpg": DDPG, "ppo": PPO}
# docs/policies.md says what each column holds
CSV_FIELDS = (
    "step", "episodes", "train_success", "eval_success", "eval_return", "p_correct",
    "corrected", "sps", "loss", "corrected_share", "offered_share", "correction_gap",
    "eval_offered", "eval_hint_agree", "eval_corrected_success", "eval_failures",
)  # fmt: skip


def agent_config(run: Run):
    """The hyperparameters of a run's agent: its preset's, with the run's overrides."""
    if run.agent not in AGENTS:
        raise ValueError(f"unknown agent {run.agent!r}; one of {', '.join(AGENTS)}")
    config = PRESETS[run.preset][run.agent]
    if run.action_range is not None:
        config = replace(config, action_range=checked_range(run.action_range))
    if run.overrides:
        overrides = checked_overrides(config, run.overrides)
        asked = run.action_range
        if asked is not None and overrides.get("action_range", asked) != asked:
            raise ValueError(
                f"action_range {asked!r} and the override action_range="
                f"{overrides['action_range']!r} disagree; give one of them"
            )
        config = replace(config, **overrides)
    return config


def checked_overrides(config, overrides: dict) -> dict:
    """Overrides as the config's own types; a name the agent has not, or a value of the
    wrong kind, is a ValueError that names it."""
    kinds = {f.name: type(getattr(config, f.name)) for f in fields(config)}
    out = {}
    for name, value in overrides.items():
        if name not in kinds:
            raise ValueError(
                f"{type(config).__name__} has no hyperparameter {name!r}; one of {', '.join(kinds)}"
            )
        try:
            typed = kinds[name](value)
        except (TypeError, ValueError):
            typed = None
        if typed is None or (type(value) is not str and typed != value):  # no silent cuts
            raise ValueError(f"{name}={value!r}: {kinds[name].__name__} expected")
        out[name] = typed
    if "action_range" in out:
        checked_range(out["action_range"])
    return out


def parse_overrides(items) -> dict:
    """`NAME=VALUE` strings (the command line's --set) as a dict; the values stay strings
    until `agent_config` gives them the config's types."""
    out = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE, e.g. imitation_weight=5")
        out[name.strip()] = value.strip()
    return out


def checked_range(action_range: str) -> str:
    if action_range not in ACTION_RANGES:
        raise ValueError(
            f"unknown action range {action_range!r}; one of {', '.join(ACTION_RANGES)}"
        )
    return action_range


def make_agent(run: Run, n_obs: int, n_act: int):
    config = agent_config(run)
    if run.agent == "ddpg":
        return DDPG(n_obs, n_act, config, run.seed, n_envs=run.envs)
    return AGENTS[run.agent](n_obs, n_act, config, run.seed)


class Scale:
    """Between the agents' [-1, 1] actions and the environment's (`action_range` in presets)."""

    def __init__(self, low, high):
        low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        self.mid, self.half = (high + low) / 2.0, (high - low) / 2.0

    @classmethod
    def of(cls, env, action_range: str = "space") -> Scale:
        """The scale of a vector environment's actions: its action space's bounds ("space"),
        or the part of them its controller executes in one tick ("reach")."""
        if checked_range(action_range) == "reach":
            return cls(*env.action_reach)
        return cls(env.single_action_space.low, env.single_action_space.high)

    def to_env(self, unit):
        return self.mid + self.half * unit

    def to_unit(self, action):
        return np.clip((action - self.mid) / self.half, -1.0, 1.0)

    def state_dict(self) -> dict:
        low, high = self.mid - self.half, self.mid + self.half
        return {"low": torch.as_tensor(low), "high": torch.as_tensor(high)}

    @classmethod
    def from_state_dict(cls, state: dict) -> Scale:
        return cls(state["low"].numpy(), state["high"].numpy())


def policy_of(agent, scale: Scale):
    return lambda obs: scale.to_env(agent.act(obs, deterministic=True))


def evaluate_episodes(agent, scale: Scale, episodes: int, seed: int, envs: int = 8,
                      supervisor=None, environments=None, corrective: bool = False):  # fmt: skip
    """The episodes (scenario, verdict, return, what ended them) of the deterministic policy,
    no corrections executed (unless `corrective`), on `environments` (`environments.py`;
    default: the HRI simulation). Success is the supervisor's verdict, whatever the
    environment."""
    if environments is None:
        environments = environments_of(Run())
    env = environments.make(envs, supervisor=supervisor, training=False, corrective=corrective)
    try:
        return run_episodes(env, policy_of(agent, scale), episodes, seed=seed)
    finally:
        env.close()


def evaluate(agent, scale: Scale, episodes: int, seed: int, envs: int = 8, supervisor=None,
             environments=None):  # fmt: skip
    """(success rate, mean return) of the deterministic policy, no corrections executed."""
    summary = evaluate_episodes(agent, scale, episodes, seed, envs, supervisor, environments)
    return summary.rate(), float(np.mean([e.ret for e in summary.episodes]))


def save(path: Path, run: Run, agent, scale: Scale, step: int, eval_success: float) -> None:
    torch.save(
        {
            "run": asdict(run),
            "state": agent.state_dict(),
            "scale": scale.state_dict(),
            "step": step,
            "eval_success": eval_success,
        },
        path,
    )


def load(path: str | Path):
    """(agent, Run, Scale) of a checkpoint: the scale its agent's actions were trained in
    (checkpoints from before it was kept were trained in the action space's bounds). Its
    environment is made to size the agent, not its model or fields function (`eval` may give
    others); one that cannot be made is a ValueError that says why."""
    ckpt = torch.load(path, weights_only=True)  # plain tensors and numbers: no code runs
    run = Run(**ckpt["run"])
    if "scale" not in ckpt:  # so that its agent's config says so too
        run = replace(run, action_range="space")
    observations, actions = task_spaces(run)
    n_obs, n_act = int(np.prod(observations.shape)), actions.shape[0]
    if "scale" in ckpt:
        scale = Scale.from_state_dict(ckpt["scale"])
    else:
        scale = Scale(actions.low, actions.high)
    agent = make_agent(run, n_obs, n_act)
    agent.load_state_dict(ckpt["state"])
    return agent, run, scale


class Interval:
    """What happened between two evaluations, for the learning curve's diagnostic columns:
    the share of environment steps with a correction executed (`corrected_share`) and
    offered, executed or not (`offered_share`); the mean distance, in [-1, 1] action units,
    from the agent's proposed action to the executed one on the components a correction
    replaced (`correction_gap`); and the mean of each quantity the agent's updates report
    (`loss`)."""

    def __init__(self):
        self.steps = self.corrected = self.offered = 0
        self.gap, self.replaced = 0.0, 0
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def acted(self, proposed_unit, executed_unit, replaced, offered) -> None:
        self.steps += len(replaced)
        self.corrected += int(replaced.any(axis=1).sum())
        self.offered += int(np.asarray(offered).any(axis=1).sum())
        self.gap += float(np.abs(executed_unit - proposed_unit)[replaced].sum())
        self.replaced += int(np.count_nonzero(replaced))

    def learnt(self, stats: dict[str, float]) -> None:
        for key, value in stats.items():
            if value is not None and np.isfinite(value):
                self.sums[key] = self.sums.get(key, 0.0) + value
                self.counts[key] = self.counts.get(key, 0) + 1

    def row(self) -> dict:
        steps = max(self.steps, 1)
        return {
            "corrected_share": round(self.corrected / steps, 4),
            "offered_share": round(self.offered / steps, 4),
            "correction_gap": round(self.gap / self.replaced, 4) if self.replaced else "",
            "loss": ";".join(f"{k}={self.sums[k] / self.counts[k]:.4g}" for k in self.sums),
        }


@dataclass
class Status:
    """Where a training run stands, for a progress line between evaluations."""

    steps: int
    step: int = 0
    episodes: int = 0
    started: float = field(default_factory=time.perf_counter)
    recent: deque = field(default_factory=lambda: deque(maxlen=50))  # the last episodes' wins
    eval_success: float | None = None  # of the last evaluation

    @property
    def train_success(self) -> float | None:
        return float(np.mean(self.recent)) if self.recent else None

    @property
    def steps_per_second(self) -> float:
        return self.step / max(time.perf_counter() - self.started, 1e-9)

    def line(self) -> str:
        """Where the run stands, as one line of a log."""
        train = "-" if self.train_success is None else f"{self.train_success:.0%}"
        evaluated = "-" if self.eval_success is None else f"{self.eval_success:.0%}"
        return (
            f"step {self.step}/{self.steps} ({self.step / self.steps:.0%}), "
            f"{self.steps_per_second:.0f} steps/s, {self.episodes} episodes; success: last "
            f"{len(self.recent)} training episodes {train}, last evaluation {evaluated}"
        )


def train(run: Run, supervisor=None, progress=None, eval_at_end: bool = True) -> dict:
    """Train; returns the final and best evaluation. `progress(status, row)` after each
    step, with the CSV row at an evaluation (None otherwise). `run.json` beside the curve
    says what the run was."""
    if run.feedback not in MODES:
        raise ValueError(f"unknown feedback mode {run.feedback!r}; one of {', '.join(MODES)}")
    if run.eval_seeds not in EVAL_SEEDS:
        raise ValueError(f"unknown eval_seeds {run.eval_seeds!r}; one of {', '.join(EVAL_SEEDS)}")
    run = located(run)  # what the checkpoints need to find its own code from anywhere
    environments = environments_of(run)
    environments.check()  # a user's environment against its model, before anything is made
    out = Path(run.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(asdict(run), indent=1) + "\n")
    rng = np.random.default_rng(run.seed)
    env = environments.make(run.envs, supervisor=supervisor)
    space = env.single_action_space
    n_obs, n_act = spaces_of(env)
    agent = make_agent(run, n_obs, n_act)
    config = agent.config
    if run.reward == "supervisor" and getattr(env, "model", None) is not None:
        check_discount(env.model, config.gamma)
    scale = Scale.of(env, config.action_range)
    feedback = Feedback(run.feedback, space.low, space.high, rng,
                        hold=getattr(config, "hold", 10))  # fmt: skip
    obs, info = env.reset(seed=run.seed)
    hint, correction, corrects = info["hint"], info["correction"], info["corrects"]
    buffer = None if agent.on_policy else ReplayBuffer(config.buffer, n_obs, n_act, rng)
    rollout_len = max(1, config.rollout // run.envs) if agent.on_policy else 0
    rollout: dict[str, list] = {}
    status = Status(run.steps)
    recent = status.recent
    episodes, corrected_steps, step, owed = 0, 0, 0, 0.0
    interval = Interval()
    best, success = -1.0, None
    next_eval = run.eval_every
    log = open(out / "learning_curve.csv", "w", newline="")
    writer = csv.DictWriter(log, CSV_FIELDS)
    writer.writeheader()
    try:
        while step < run.steps:
            # ---- the agent's action, and what the feedback mode makes of the correction
            if not agent.on_policy and step < config.learning_starts:
                unit = rng.uniform(-1.0, 1.0, (run.envs, n_act))
            else:
                unit = agent.act(obs)
            proposed = scale.to_env(np.clip(unit, -1.0, 1.0))  # within the agent's range
            executed, replaced = feedback.executed(proposed, correction, corrects)
            executed_unit = scale.to_unit(executed)
            if agent.on_policy:  # its own sample, unclamped, where no correction replaced it
                executed_unit = np.where(replaced, executed_unit, unit)
            corrected_steps += int(replaced.any(axis=1).sum())
            interval.acted(proposed_unit=np.clip(unit, -1.0, 1.0),
                           executed_unit=scale.to_unit(executed), replaced=replaced,
                           offered=corrects)  # fmt: skip
            agent.observe(obs)
            if agent.on_policy:
                logp, value = agent.log_prob_and_value(obs, executed_unit)
            next_obs, reward, terminated, truncated, info = env.step(executed)
            done = terminated | truncated
            real_next = next_obs.copy()  # the last observation of an episode that reset itself
            for i in np.flatnonzero(done):
                real_next[i] = info["final_obs"][i]
            # ---- learn from what was executed
            if agent.on_policy:
                final_value = np.zeros(run.envs)
                if truncated.any():
                    final_value[truncated] = agent.value(real_next[truncated])
                for key, val in (
                    ("obs", obs), ("action", executed_unit), ("logp", logp), ("value", value),
                    ("reward", reward), ("done", terminated.astype(np.float32)),
                    ("reset", done.astype(np.float32)), ("final_value", final_value),
                    ("hint", hint.astype(np.float32)), ("corrected", replaced.astype(np.float32)),
                ):  # fmt: skip
                    rollout.setdefault(key, []).append(val)
                if len(rollout["obs"]) == rollout_len:
                    batch = {k: np.array(v) for k, v in rollout.items()}
                    batch["last_value"] = agent.value(next_obs)
                    interval.learnt(agent.update(batch, feedback.uses_hints, feedback.imitates))
                    rollout = {}
            else:
                buffer.add(obs, executed_unit, reward, real_next, terminated, hint, replaced)
                if step >= config.learning_starts:
                    owed += config.updates_per_step * run.envs
                    while owed >= 1.0:
                        batch = buffer.sample(config.batch)
                        interval.learnt(agent.update(batch, feedback.uses_hints, feedback.imitates))
                        owed -= 1.0
            # ---- the feedback for the next action, and the episodes that ended
            hint, correction, corrects = info["hint"], info["correction"], info["corrects"]
            if done.any():
                ended = getattr(agent, "episodes_ended", None)  # DDPG restarts its noise
                if ended is not None:
                    ended(np.flatnonzero(done))
                wins = info["final_info"]["success"][done]
                recent.extend(wins)
                feedback.episodes_ended(wins, rows=np.flatnonzero(done))
                episodes += int(done.sum())
            obs = next_obs
            step += run.envs
            status.step, status.episodes = step, episodes
            if progress is not None:
                progress(status, None)
            if step >= next_eval or (eval_at_end and step >= run.steps):
                next_eval += run.eval_every
                where = dict(seed=10_000 + (step if run.eval_seeds == "by-step" else 0),
                             envs=min(8, run.eval_episodes), environments=environments)  # fmt: skip
                alone = evaluate_episodes(agent, scale, run.eval_episodes, **where)
                success = alone.rate()
                helped = None
                if run.eval_corrected:  # the same episodes, the corrections executed
                    helped = evaluate_episodes(agent, scale, run.eval_episodes, corrective=True,
                                               **where).rate()  # fmt: skip
                agreement = alone.agreement()
                row = {
                    "step": step,
                    "episodes": episodes,
                    "train_success": round(float(np.mean(recent)) if recent else 0.0, 4),
                    "eval_success": round(success, 4),
                    "eval_return": round(float(np.mean([e.ret for e in alone.episodes])), 2),
                    "p_correct": round(feedback.decay.p, 3) if run.feedback == "decay" else "",
                    "corrected": corrected_steps,
                    "sps": round(status.steps_per_second, 1),
                    **interval.row(),
                    "eval_offered": round(alone.offered / max(alone.ticks, 1), 4),
                    "eval_hint_agree": "" if agreement is None else round(agreement, 4),
                    "eval_corrected_success": "" if helped is None else round(helped, 4),
                    "eval_failures": ";".join(f"{k}={v}" for k, v in alone.failures().items()),
                }
                interval = Interval()
                writer.writerow(row)
                log.flush()
                save(out / "last.pt", run, agent, scale, step, success)
                if success >= best:
                    best = success
                    save(out / "best.pt", run, agent, scale, step, success)
                status.eval_success = success
                if progress is not None:
                    progress(status, row)
    finally:
        log.close()
        env.close()
    return {"final_success": success, "best_success": best, "steps": step, "episodes": episodes}
