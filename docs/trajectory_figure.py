"""Draw docs/trajectory-constraints.png: example paths with their fitted arcs and memberships.

python docs/trajectory_figure.py
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cep_supervisor.adapters.sim.scripted import hri_episode  # noqa: E402
from cep_supervisor.engine import trajectory as T  # noqa: E402

OUT = Path(__file__).with_name("trajectory-constraints.png")


def place_path(scenario: str) -> np.ndarray:
    """The TCP during the Place step of a scripted episode (from displacement -0.1 on)."""
    tcp = np.array([m["fields"]["tcp"] for m in hri_episode(scenario)])
    return tcp[np.abs(tcp[:, 1]) >= 0.1 - 1e-9]


def examples() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(3)
    wrong = np.array([0.65, -0.1, 0.1]) + np.outer(np.arange(30), [0.004, -0.002, 0.0])
    th = np.radians(np.linspace(0, 200, 60))
    tilted = np.c_[0.5 + 0.08 * np.cos(th), 0.08 * np.sin(th), 0.1 + 0.04 * np.sin(th)]
    tilted += rng.uniform(-0.002, 0.002, tilted.shape)
    return [
        ("HRI Place, worker left:\nthe intended approach", place_path("cooperative-left")),
        ("HRI Place, worker right:\nthe mirror image", place_path("cooperative-right")),
        ("leaving in the wrong\ndirection (+x)", wrong),
        ("a noisy arc in a tilted plane\n(noise up to 2 mm)", tilted),
    ]


def main() -> None:
    items = examples()
    fig = plt.figure(figsize=(4.2 * len(items), 7.5))
    for col, (title, pts) in enumerate(items):
        found = T.fit(T.stats_of_path(pts))
        f = {k: v[0] for k, v in found.items()}
        ax = fig.add_subplot(2, len(items), col + 1)
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=3, label="path")
        ax.plot(*pts[0, :2], "go", label="first")
        ax.plot(*pts[-1, :2], "rs", label="last")
        if math.isfinite(f["radius"]):
            s = np.linspace(0, 2 * math.pi, 200)
            circle = f["centre"] + f["radius"] * (
                np.cos(s)[:, None] * f["u"] + np.sin(s)[:, None] * f["v"]
            )
            ax.plot(circle[:, 0], circle[:, 1], "k--", lw=0.8, label="fitted circle")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(
            f"{title}\nArc: {f['angle']:+.1f} deg, r {f['radius']:.3f} m, l {f['length']:.3f} m",
            fontsize=9,
        )
        if col == 0:
            ax.legend(fontsize=7, loc="best")
        bars = fig.add_subplot(2, len(items), len(items) + col + 1)
        degree = T.fuzzy_membership((pts[-1] - pts[0])[None])[0]
        colors = ["tab:red" if d >= 50 else "tab:blue" for d in degree]
        bars.bar(np.arange(1, 27), degree, color=colors)
        bars.set_ylim(0, 100)
        names = [  # each class by its number and direction, e.g. 10 (-1,-1,0)
            f"{k} ({','.join(f'{int(c):d}' for c in T.CLASSES[k - 1])})" for k in range(1, 27)
        ]
        bars.set_xticks(range(1, 27), names, rotation=90, fontsize=6)
        bars.set_xlabel("direction class (number and direction x,y,z)")
        bars.set_ylabel("membership")
        bars.axhline(50, color="grey", lw=0.5)
    fig.suptitle(
        "Trajectory constraints: the fitted arc (top) and the 26 direction "
        "memberships of the movement (bottom; red: >= 50)"
    )
    fig.tight_layout()
    fig.savefig(OUT, dpi=110)
    print(OUT)


if __name__ == "__main__":
    main()
