"""Make the shipped recordings: one episode each of the MuJoCo simulation, judged by a
supervisor daemon that records it (MCAP: the state, feedback and event channels, as any
`serve --record` file).

    python -m cep_supervisor.adapters.sim.recordings recordings/
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cep_supervisor.lang import load_model

from .agent import EpisodeResult, ending, local_daemon, terminal_conditions
from .controllers import ScriptedExpert
from .env import HriDisassemblyEnv
from .supervision import ZenohSupervisor

# name: (scenario, controller, seed, what it shows)
RECORDINGS = {
    "cooperative-left": (
        "cooperative-left",
        "expert",
        0,
        "worker on the left, cooperative: the peg comes out to the right (-y), away from the "
        "worker, and goes to the cube at (0.55, -0.25)",
    ),
    "cooperative-right": (
        "cooperative-right",
        "expert",
        0,
        "the mirror image: out to the left (+y), then to the cube at (0.55, 0.25)",
    ),
    "collaborative-left": (
        "collaborative-left",
        "expert",
        0,
        "worker on the left, collaborative: the peg comes out towards the worker, who takes it",
    ),
    "collaborative-right": (
        "collaborative-right",
        "expert",
        0,
        "the mirror image, towards a worker on the right",
    ),
    "switch-side": (
        "switch-side",
        "expert",
        0,
        "cooperative; the worker walks from the left to the right mid-extraction, the "
        "situation changes from CooperativeHumanLeft to CooperativeHumanRight and the robot "
        "turns round and extracts the other way",
    ),
    "wrong-way": (
        "cooperative-left",
        "wrong-way",
        0,
        "a failure: cooperative, worker on the left, but the robot extracts towards the "
        "worker; the supervisor ends it with Incorrect disassembly (-50)",
    ),
}


def make_recordings(folder: Path) -> list[tuple[Path, EpisodeResult]]:
    model = load_model("hri_disassembly")
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, (scenario, policy, seed, _) in RECORDINGS.items():
        path = folder / f"{name}.mcap"
        with local_daemon(model, record=path) as (_, client):
            out.append((path, _episode(client, model, scenario, policy, seed)))
    return out


def _episode(client, model, scenario: str, policy: str, seed: int) -> EpisodeResult:
    """One episode, and nothing after it (a vector environment would start the next)."""
    supervisor = ZenohSupervisor(client, timeout=10.0, owns_client=False)
    env = HriDisassemblyEnv(model=model, supervisor=supervisor)
    obs, _ = env.reset(seed=seed, options={"scenario": scenario})
    controller = ScriptedExpert(env.task.physics.start, wrong_way=policy == "wrong-way")
    ret = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(controller(obs)[0])
        ret += reward
        if terminated or truncated:
            env.close()
            return EpisodeResult(
                scenario,
                info["verdict"] or "truncated",
                ret,
                int(env.task.step_count[0]),
                ending(info["fired"], terminal_conditions(model)),
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    for path, result in make_recordings(parser.parse_args().folder):
        ended = ", ".join(result.ended_by)
        print(f"{path}: {result.verdict} ({ended}) after {result.length} ticks, "
              f"{path.stat().st_size / 1024:.0f} KiB")  # fmt: skip
