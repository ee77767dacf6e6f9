"""Draw docs/sim-episodes.png: one expert episode of each scenario in the MuJoCo simulation,
seen from above, with the supervisor's verdict.

    python docs/sim_figure.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from cep_supervisor.adapters.camera_skeleton.coco import BONES  # noqa: E402
from cep_supervisor.adapters.sim import scene  # noqa: E402
from cep_supervisor.adapters.sim.controllers import ScriptedExpert  # noqa: E402
from cep_supervisor.adapters.sim.env import HriDisassemblyEnv  # noqa: E402
from cep_supervisor.adapters.sim.worker import SCENARIOS  # noqa: E402

OUT = Path(__file__).with_name("sim-episodes.png")
ARMS = {5, 6, 7, 8, 9, 10}  # shoulders, elbows, wrists


def episode(scenario: str, seed: int):
    env = HriDisassemblyEnv()
    obs, _ = env.reset(seed=seed, options={"scenario": scenario})
    expert = ScriptedExpert(env.task.physics.start[0])
    tcp, worker, ret = [env.task.physics.tcp[0].copy()], [env.task.worker.position[0].copy()], 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(expert(obs)[0])
        ret += reward
        tcp.append(env.task.physics.tcp[0].copy())
        worker.append(env.task.worker.position[0].copy())
        if terminated or truncated:
            keypoints = env.task.keypoints[0].copy()
            return np.array(tcp), np.array(worker), keypoints, info["verdict"], ret, len(tcp) - 1


def main() -> None:
    fig, axes = plt.subplots(2, 3, figsize=(13, 8.5), sharex=True, sharey=True)
    bx, by = scene.BASE_CENTRE
    sx, sy, _ = scene.BASE_SIZE
    for ax, name in zip(axes.flat, SCENARIOS, strict=True):
        tcp, worker, keypoints, verdict, ret, ticks = episode(name, seed=4)
        ax.add_patch(Rectangle((bx - sx / 2, by - sy / 2), sx, sy, color="0.75", label="base"))
        ax.add_patch(Rectangle((bx - 0.01, by - sy / 2), 0.02, sy, color="0.55", label="slot"))
        for k, (x, y) in enumerate(scene.TARGETS.values()):
            ax.add_patch(
                Rectangle(
                    (x - 0.02, y - 0.02), 0.04, 0.04, color="tab:red",
                    label="place targets" if k == 0 else None,
                )
            )  # fmt: skip
        ax.plot(
            worker[:, 0], worker[:, 1], color="tab:blue", lw=1, alpha=0.6, label="worker's path"
        )
        for a, b in BONES:
            if a in ARMS and b in ARMS:  # from above, the arms are what reaches the table
                ax.plot(keypoints[[a, b], 0], keypoints[[a, b], 1], color="tab:blue", lw=1.5)
        ax.plot([], [], color="tab:blue", lw=1.5, label="worker's arms (last tick)")
        ax.scatter(*keypoints[0, :2], color="tab:blue", s=40, label="worker's head")
        ax.scatter(tcp[:, 0], tcp[:, 1], c=np.arange(len(tcp)), cmap="viridis", s=4, zorder=3)
        ax.plot([], [], color="tab:green", label="TCP (colour: time)")
        ax.set_title(f"{name}\n{verdict} after {ticks} ticks, return {ret:+.0f}", fontsize=10)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="lower left", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("x (m, robot frame)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    axes[0, 0].set_xlim(-0.55, 0.9)
    axes[0, 0].set_ylim(-0.7, 0.7)
    fig.suptitle("The scripted expert in the MuJoCo simulation, judged by the supervisor")
    fig.tight_layout()
    fig.savefig(OUT, dpi=110)
    print(OUT)


if __name__ == "__main__":
    main()
