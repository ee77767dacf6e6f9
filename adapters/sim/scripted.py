"""Scripted, kinematic episodes of the HRI disassembly task (docs/simulation.md), as state messages.

No physics: the TCP follows a scripted path and the worker's COCO-17 skeleton is placed at a
scripted spot. These streams are the bundled examples of the demo, the fixtures of the HRI model
tests and the input of the engine benchmark; the MuJoCo simulation produces the real thing.

    python -m cep_supervisor.adapters.sim.scripted OUTDIR   # writes one JSONL file per scenario
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from cep_supervisor.adapters.camera_skeleton.coco import STANDING

DT = 0.01
TCP_START = np.array([0.65, 0.0, 0.10])
TARGET_LEFT_WORKER = np.array([0.55, -0.25])  # the cube opposite a worker on the robot's left
TARGET_RIGHT_WORKER = np.array([0.55, 0.25])
MAX_STEPS = 1000

WORKER_SPOTS = {"behind": (-0.45, 0.0), "left": (0.40, 0.60), "right": (0.40, -0.60)}

SCENARIOS = {
    # name: (hri_mode, worker side, how the robot extracts, switch)
    "cooperative-left": "extract away from a worker on the left, then place on the right",
    "cooperative-right": "extract away from a worker on the right, then place on the left",
    "collaborative-left": "extract towards a worker on the left, who takes the part",
    "collaborative-right": "extract towards a worker on the right, who takes the part",
    "switch-side": "cooperative; the worker moves from the left to the right mid-extraction",
    "wrong-way": "cooperative, worker on the left, but the robot extracts towards the worker",
}


def skeleton(side: str, rng: np.random.Generator | None = None, noise: float = 0.0) -> np.ndarray:
    """The 17 keypoints (robot frame) of a worker standing at `side`."""
    cx, cy = WORKER_SPOTS[side]
    points = STANDING.copy()
    if side == "right":
        points[:, 1] *= -1
    if side == "behind":
        points[:, 0] *= -1
    points[:, 0] += cx
    points[:, 1] += cy
    if noise and rng is not None:
        points += rng.uniform(-noise, noise, points.shape)
    return points


def _toward(tcp: np.ndarray, goal: np.ndarray, speed: float) -> np.ndarray:
    delta = goal - tcp[:2]
    dist = float(np.hypot(*delta))
    step = delta if dist <= speed else delta / dist * speed
    return tcp + np.array([step[0], step[1], 0.0])


def _place_path(start: np.ndarray, y_sign: float, speed: float, radius: float = 0.09):
    """Waypoints after the extraction: a circular arc of `radius` from `start` onto the cube,
    turning clockwise towards -x after an extraction to -y (counter-clockwise after +y)."""
    target = TARGET_RIGHT_WORKER if y_sign > 0 else TARGET_LEFT_WORKER
    s = np.asarray(start[:2], dtype=float)
    chord = target - s
    length = float(np.hypot(*chord))
    d = chord / length
    side = np.array([d[1], -d[0]]) if y_sign < 0 else np.array([-d[1], d[0]])
    centre = (s + target) / 2 + math.sqrt(max(radius**2 - (length / 2) ** 2, 0.0)) * side
    a0 = math.atan2(*(s - centre)[::-1])
    a1 = math.atan2(*(target - centre)[::-1])
    sweep = (a1 - a0) % (2 * math.pi)
    if y_sign < 0:  # clockwise
        sweep -= 2 * math.pi
    n = max(2, math.ceil(abs(sweep) * radius / speed))
    return [
        centre + radius * np.array([math.cos(a0 + sweep * k / n), math.sin(a0 + sweep * k / n)])
        for k in range(1, n + 1)
    ]


def hri_episode(
    scenario: str,
    *,
    env=0,
    episode: int = 0,
    seq0: int = 0,
    wait: int = 20,
    speed: float = 0.005,
    seed: int | None = None,
    noise: float = 0.0,
) -> list[dict]:
    """The state messages of one scripted episode."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; one of {', '.join(SCENARIOS)}")
    rng = np.random.default_rng(seed)
    collaborative = scenario.startswith("collaborative")
    side = "right" if scenario.endswith("right") else "left"
    # the direction of extraction: away from the worker (cooperative) or towards (collaborative)
    toward_worker = collaborative or scenario == "wrong-way"
    y_sign = (1.0 if side == "left" else -1.0) * (1.0 if toward_worker else -1.0)
    tcp = TCP_START.copy()
    messages = []
    phase = "wait"
    place: list[np.ndarray] = []
    switched = False
    for step in range(MAX_STEPS):
        prev = tcp.copy()
        worker = "behind" if step < wait else side
        if phase == "wait" and step > wait:
            phase = "extract"
        if phase == "extract":
            tcp = tcp + np.array([0.0, y_sign * speed, 0.0])
            disp = tcp[1] - TCP_START[1]
            if scenario == "switch-side" and not switched and abs(disp) >= 0.05:
                side, switched = "right", True
            if switched and y_sign < 0 and side == "right":
                y_sign = 1.0  # the worker moved: extract away from it, now towards +y
                tcp = prev + np.array([0.0, y_sign * speed, 0.0])
            moved = abs(tcp[1] - TCP_START[1])
            if toward_worker and moved >= 0.1 - 1e-9:
                phase = "done"  # the worker takes the part (or, the wrong way, it is over)
            elif moved >= 0.115:
                phase = "place"
                place = _place_path(tcp, y_sign, speed)
        elif phase == "place":
            tcp = _toward(tcp, place[0], speed)
            if np.hypot(*(tcp[:2] - place[0])) < 1e-9:
                place.pop(0)
            target_now = TARGET_RIGHT_WORKER if y_sign > 0 else TARGET_LEFT_WORKER
            if not place or np.hypot(*(tcp[:2] - target_now)) <= 0.015:
                phase = "done"
        if switched:
            worker = side
        target = TARGET_LEFT_WORKER if side == "left" else TARGET_RIGHT_WORKER
        disp = tcp[1] - TCP_START[1]
        messages.append(
            {
                "v": 1,
                "env": env,
                "episode": episode,
                "step": step,
                "t": round(step * DT, 6),
                "seq": seq0 + step,
                "reset": step == 0,
                "action": [float(tcp[0] - prev[0]), float(tcp[1] - prev[1])],
                "fields": {
                    "tcp": [float(v) for v in tcp],
                    "tcp_prev": [float(v) for v in prev],
                    "force": [0.0, 0.0, 0.0],
                    "keypoints": skeleton(worker, rng, noise).tolist(),
                    "target": [float(v) for v in target],
                    "hri_mode": 1.0 if collaborative else 0.0,
                    "progress": float(min(1.0, abs(disp) / 0.1)),
                    "t_ep": step / MAX_STEPS,
                },
            }
        )
        if phase == "done":
            break
    return messages


def write_examples(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, name in enumerate(SCENARIOS):
        path = folder / f"{name}.jsonl"
        with open(path, "w", encoding="utf-8") as fh:
            for msg in hri_episode(name, episode=i, seed=i):
                fh.write(json.dumps(msg, separators=(",", ":")) + "\n")
        paths.append(path)
    return paths


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("outdir", type=Path)
    for p in write_examples(parser.parse_args().outdir):
        print(p)
