"""The paper's Table 3 protocol against the simulated robot: two part tolerances (1e-3 m and
5e-4 m) x cooperative and collaborative x worker left, right and switching sides, 20 attempts
each, through the CAN link (virtual bus) with the 3 N safety stop, the scripted expert as the
policy and the supervisor's verdicts (a safety stop is a failure). With tracker faults
(`--misidentify`, `--phantom`, `--swap`) it runs every attempt twice, with the skeleton feed's
robot self-filter off and on (the same seeds), side by side.

    python -m cep_supervisor.adapters.iiwa_fri.table3 [--attempts 20] [--misidentify 0.01]
        [--self-filter both|on|off] [--out table.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig
from cep_supervisor.adapters.camera_skeleton.selffilter import DEFAULT_FILTER, FilterConfig
from cep_supervisor.adapters.sim.controllers import ScriptedExpert
from cep_supervisor.adapters.sim.env import HriDisassemblyEnv
from cep_supervisor.adapters.sim.physics import Physics, PhysicsConfig
from cep_supervisor.adapters.sim.task import TaskConfig

from .link import LinkedPhysics, RobotLink, open_bus
from .robot import SafetyConfig, SimulatedRobot

TOLERANCES = (1e-3, 5e-4)
MODES = ("cooperative", "collaborative")
SIDES = {
    "L": dict(side="left"),
    "R": dict(side="right"),
    "L-R": dict(side="left", switch_side=True),
}


def attempt_all(
    tolerance: float,
    scenario: dict,
    attempts: int,
    seed: int,
    skeleton: FaultConfig,
    self_filter: FilterConfig | None = DEFAULT_FILTER,
    safety: SafetyConfig | None = None,
) -> dict:
    robot_bus, controller_bus = open_bus(channel=f"table3-{tolerance}"), None
    try:
        controller_bus = open_bus(channel=f"table3-{tolerance}")
        robot = SimulatedRobot(
            robot_bus, Physics(1, PhysicsConfig(tolerance=tolerance)), safety=safety
        )
        link = RobotLink(controller_bus)
        env = HriDisassemblyEnv(
            physics=LinkedPhysics(
                link, reset_robot=robot.reset, pump=robot.step, config=robot.physics.config
            ),
            config=TaskConfig(skeleton=skeleton, self_filter=self_filter),
        )
        out = {"success": 0, "failure": 0, "no verdict": 0, "safety stops": 0, "max force": 0.0}
        for k in range(attempts):
            obs, _ = env.reset(seed=seed + k, options={"scenario": scenario})
            expert = ScriptedExpert(env.task.physics.start[0])
            while True:
                obs, _, terminated, truncated, info = env.step(expert(obs)[0])
                out["max force"] = max(
                    out["max force"], float(np.linalg.norm(robot.external_force))
                )
                if terminated or truncated:  # a safety stop terminates it as a failure
                    break
            out[info["verdict"] or "no verdict"] += 1
            out["safety stops"] += info["safety_stop"]
        return out
    finally:
        for bus in (robot_bus, controller_bus):
            if bus is not None:
                bus.shutdown()


FILTERS = {"off": None, "on": FilterConfig()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    for name, what in (
        ("misidentify", "keypoints on the robot's links"),
        ("phantom", "the robot taken for the person"),
        ("swap", "worker and phantom swapping identities"),
    ):
        parser.add_argument(
            f"--{name}", type=float, default=0.0, help=f"per frame probability: {what}"
        )
    parser.add_argument(
        "--self-filter",
        choices=("both", "on", "off"),
        default=None,
        help="the skeleton feed's robot self-filter (default: both, side by side, where the "
        "tracker misidentifies; on otherwise)",
    )
    args = parser.parse_args()
    skeleton = FaultConfig(
        noise=0.02, misidentify=args.misidentify, phantom=args.phantom, swap=args.swap
    )
    faulty = args.misidentify or args.phantom or args.swap
    which = args.self_filter or ("both" if faulty else "on")
    filters = ("off", "on") if which == "both" else (which,)
    rows, total, won = [], 0, dict.fromkeys(filters, 0)
    for tolerance in TOLERANCES:
        for mode in MODES:
            for label, side in SIDES.items():
                scenario = {"mode": mode, "switch_mode": False, "switch_side": False, **side}
                results = {}
                for f in filters:
                    r = attempt_all(
                        tolerance, scenario, args.attempts, args.seed, skeleton, FILTERS[f]
                    )
                    results[f] = r
                    won[f] += r["success"]
                total += args.attempts
                rows.append((tolerance, mode, label, results))
                wins = ", ".join(f"filter {f} {r['success']}/{args.attempts}"
                                 for f, r in results.items())  # fmt: skip
                print(f"{tolerance:g} m {mode} {label}: {wins}", flush=True)
    text = _table(rows, filters, args.attempts, won, total)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


def _table(rows, filters, attempts, won, total) -> str:
    """The Markdown table; a column per self-filter setting where there are two."""
    two = len(filters) > 1

    def cells(key, fmt=str):
        def of(results):
            return " / ".join(fmt(results[f][key]) for f in filters)

        return of

    heads = ["success", "failure", "no verdict", "safety stops", "max external force (N)"]
    if two:
        heads = [f"success, filter {f}" for f in filters] + [
            f"{h} (filter {' / '.join(filters)})" for h in heads[1:]
        ]
    lines = [
        "| tolerance (m) | mode | worker | " + " | ".join(heads) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in heads) + " |",
    ]
    for tolerance, mode, label, results in rows:
        success = [f"{results[f]['success']}/{attempts}" for f in filters]
        rest = [
            cells("failure")(results),
            cells("no verdict")(results),
            cells("safety stops")(results),
            cells("max force", lambda v: f"{v:.2f}")(results),
        ]
        lines.append(f"| {tolerance:g} | {mode} | {label} | " + " | ".join(success + rest) + " |")
    overall = [f"{won[f]}/{total} ({won[f] / total:.1%})" for f in filters]
    lines.append("| all | | | " + " | ".join(overall + [""] * 4) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
