"""Run episodes of the simulation with a reference controller and count the supervisor's
verdicts: what `cep-supervisor sim` does.

The supervisor is the engine in this process, or a daemon over Zenoh: then this process is an
agent of the wire protocol, and the daemon sees (and can record) every sample.
"""

from __future__ import annotations

import socket
from collections import defaultdict
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .controllers import RandomPolicy, ScriptedExpert
from .env import HriDisassemblyVectorEnv

POLICIES = ("expert", "random", "wrong-way")
SAFETY_STOP = "robot safety stop"  # what ended an episode the robot's safety stopped (a failure)


@dataclass
class EpisodeResult:
    scenario: str
    verdict: str  # success, failure, or truncated (no verdict within max_steps)
    ret: float
    length: int
    ended_by: tuple[str, ...] = ()  # the conditions whose verdict ended it

    def __post_init__(self):
        self.ended_by = tuple(self.ended_by)


@dataclass
class Summary:
    """The counted episodes, and how the policy stood to the supervisor's corrective feedback
    on their ticks: `offered` ticks had a correction for the policy's next action (executed or
    not), `hinted` components a hint, and `agreed` of those the policy's next action already
    pointed the hinted way (docs/results.md uses these to tell a policy that learnt the
    corrections from one that was only rescued by them)."""

    episodes: list[EpisodeResult] = field(default_factory=list)
    ticks: int = 0
    offered: int = 0
    hinted: int = 0
    agreed: int = 0

    def agreement(self) -> float | None:
        """The share of hinted components on which the next action went the hinted way."""
        return self.agreed / self.hinted if self.hinted else None

    def failures(self) -> dict[str, int]:
        """What ended the failed episodes, by kind of scenario ("cooperative: On time"), most
        frequent first."""
        counts: dict[str, int] = defaultdict(int)
        for e in self.episodes:
            if e.verdict != "success":
                counts[f"{e.scenario.split('-')[0]}: {', '.join(e.ended_by) or e.verdict}"] += 1
        return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))

    def rate(self, verdict: str = "success") -> float:
        if not self.episodes:
            return 0.0
        return sum(e.verdict == verdict for e in self.episodes) / len(self.episodes)

    def by_scenario(self) -> dict[str, list[EpisodeResult]]:
        out: dict[str, list[EpisodeResult]] = defaultdict(list)
        for e in self.episodes:
            out[e.scenario].append(e)
        return dict(sorted(out.items()))

    def means(self, episodes: list[EpisodeResult] | None = None) -> tuple[str, str]:
        """The mean return and mean episode length (of some episodes), as table cells."""
        episodes = self.episodes if episodes is None else episodes
        return (f"{np.mean([e.ret for e in episodes]):+.1f}",
                f"{np.mean([e.length for e in episodes]):.0f}")  # fmt: skip

    def verdict_table(self, title: str):
        """Each scenario's episodes, verdicts, mean return and length (`cep-supervisor sim`)."""
        from rich.table import Table

        table = Table(title=title)
        for col in ("scenario", "episodes", "success", "failure", "no verdict", "mean return",
                    "mean episode length (ticks)"):  # fmt: skip
            table.add_column(col, justify="left" if col == "scenario" else "right", no_wrap=True)
        for name, eps in self.by_scenario().items():
            counts = [sum(e.verdict == v for e in eps) for v in ("success", "failure", "truncated")]
            table.add_row(name, str(len(eps)), *map(str, counts), *self.means(eps))
        return table


def demo_table(title: str, results: dict[str, Summary], situations: dict[int, list[str]]):
    """Each scenario's verdicts, the situations seen (in order), what ended its episodes,
    mean return and length (`cep-supervisor demo`)."""
    from collections import Counter

    from rich.table import Table

    table = Table(title=title)
    numeric = ("mean return", "mean episode length (ticks)")
    for col in ("scenario", "verdicts", "situations seen", "ended by", *numeric):
        table.add_column(col, justify="right" if col in numeric else "left")
    for k, (name, summary) in enumerate(results.items()):
        verdicts = Counter(e.verdict for e in summary.episodes)
        ended = Counter(c for e in summary.episodes for c in set(e.ended_by))
        table.add_row(name, ", ".join(f"{v} {n}" for n, v in verdicts.most_common()),
                      "\n".join(situations[k]),
                      "\n".join(f"{c} x{v}" for c, v in ended.most_common()),
                      *summary.means())  # fmt: skip
    return table


def situations_seen(recording, scenarios: list[str]) -> dict[int, list[str]]:
    """Per scenario (its index in `scenarios`), the situations that started in a demo's
    recording, in the order they first started (its environments are "<scenario>-<row>")."""
    from cep_supervisor.service.recording import decoded

    seen: dict[int, list[str]] = {k: [] for k in range(len(scenarios))}
    for _, ev in decoded(recording, "events"):
        k = scenarios.index(str(ev["env"]).rsplit("-", 1)[0])
        if ev["kind"] == "start" and ev["element"] == "situation" and ev["name"] not in seen[k]:
            seen[k].append(ev["name"])
    return seen


def terminal_conditions(model) -> set[tuple[str, str]]:
    """(solution, condition) of every condition that ends an episode."""
    return {
        (sol.name, cond.name)
        for sol in model.solutions
        for cond in sol.conditions
        if cond.terminate
    }


def ending(fired: list[dict], terminal: set[tuple[str, str]]) -> list[str]:
    """The names of the fired conditions that end the episode."""
    return [f["condition"] for f in fired if (f["solution"], f["condition"]) in terminal]


def make_policy(name: str, env: HriDisassemblyVectorEnv, rng: np.random.Generator):
    if name in ("expert", "wrong-way"):
        return ScriptedExpert(env.task.physics.start, wrong_way=name == "wrong-way")
    if name == "random":
        return RandomPolicy(env.single_action_space.low, env.single_action_space.high, rng)
    raise ValueError(f"unknown policy {name!r}; one of {', '.join(POLICIES)}")


def run_episodes(
    env: HriDisassemblyVectorEnv,
    policy,
    episodes: int,
    seed: int = 0,
    progress: Callable[[EpisodeResult], None] | None = None,
) -> Summary:
    """Run `episodes` whole episodes over the vector environment's rows with a policy (one of
    POLICIES, or a function of the observations); `progress` is called with each finished
    episode. The environment is the HRI one, or any with its info layout (`final_info`'s
    `success`, `failure`, `fired`, `step`, and optionally `safety_stop`)."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    act = make_policy(policy, env, rng) if isinstance(policy, str) else policy
    space = env.single_action_space
    middle = (np.asarray(space.low) + np.asarray(space.high)) / 2.0
    n = env.num_envs
    labels = _labels(env, np.arange(n))
    terminal = terminal_conditions(env.core.model if hasattr(env, "core") else env.model)
    returns = np.zeros(n)
    summary = Summary()
    started = n  # episodes begun; only the first `episodes` of them are counted
    counting = np.arange(n) < episodes
    while len(summary.episodes) < episodes:
        action = act(obs)
        hint, offered = info["hint"][counting], info["corrects"][counting].any(axis=1)
        went = np.sign(np.asarray(action, dtype=np.float64)[counting] - middle)
        summary.ticks += int(counting.sum())
        summary.offered += int(offered.sum())
        summary.hinted += int(np.count_nonzero(hint))
        summary.agreed += int(np.count_nonzero((hint != 0) & (went == hint)))
        obs, reward, terminated, truncated, info = env.step(action)
        returns += reward
        done = np.flatnonzero(terminated | truncated)
        for i in done:
            final = info["final_info"]
            verdict = (
                "success"
                if final["success"][i]
                else "failure"
                if final["failure"][i]
                else ("truncated")
            )
            ended_by = ending(final["fired"][i], terminal)
            if "safety_stop" in final and final["safety_stop"][i]:  # the HRI task's only
                ended_by.append(SAFETY_STOP)
            result = EpisodeResult(
                labels[i], verdict, float(returns[i]), int(final["step"][i]), ended_by
            )
            if counting[i]:
                summary.episodes.append(result)
                if progress is not None:
                    progress(result)
            returns[i] = 0.0
            counting[i] = started < episodes
            started += 1
        if len(done):
            for i, label in zip(done, _labels(env, done), strict=True):
                labels[i] = label
    return summary


def _labels(env, rows) -> list[str]:
    """What each row's episode is: the HRI scenario, or a Gymnasium environment's id (any
    vector environment with the HRI environment's info layout, e.g.
    `policies.wrapper.SupervisorVectorEnv`)."""
    if hasattr(env, "task"):
        return env.task.worker.describe(rows)
    return [env.env_id] * len(rows)


# ------------------------------------------------------------------ through a local daemon
@contextmanager
def local_daemon(model, *, record=None, rerun=None, port: int | None = None, backend=None):
    """A supervisor daemon in this process on loopback (a free port unless given), and a
    client connected to it: yields (daemon, client)."""
    from cep_supervisor.service.client import SupervisorClient
    from cep_supervisor.service.daemon import Daemon, DaemonOptions
    from cep_supervisor.service.transport import ZenohOptions

    port = port or _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    daemon = Daemon(
        model,
        ZenohOptions(listen=[endpoint]),
        DaemonOptions(
            record=str(record) if record else None,
            rerun=str(rerun) if rerun else None,
            backend=backend,
        ),
    )
    daemon.start()
    client = SupervisorClient(connect=[endpoint])
    try:
        client.wait_for_supervisor(timeout=20)
        yield daemon, client
    finally:
        client.close()
        daemon.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_through_daemon(
    client,
    model,
    scenario: str,
    episodes: int,
    *,
    policy: str = "expert",
    env_base: int = 0,
    env_prefix: str | None = None,
    seed: int = 0,
    config=None,
) -> Summary:
    """`episodes` episodes of one scenario, one environment each, judged by the daemon that
    `client` reaches (lock-step over Zenoh)."""
    from .supervision import ZenohSupervisor

    supervisor = ZenohSupervisor(
        client, env_base=env_base, env_prefix=env_prefix, timeout=10.0, owns_client=False
    )
    env = HriDisassemblyVectorEnv(
        episodes, model=model, supervisor=supervisor, scenario=scenario, config=config
    )
    try:
        return run_episodes(env, policy, episodes, seed=seed)
    finally:
        env.close()
