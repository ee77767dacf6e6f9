"""The paper's Table 3 protocol against the simulated robot: two part tolerances (1e-3 m and
5e-4 m) x cooperative and collaborative x worker left, right and switching sides, 20 attempts
each, through the CAN link (virtual bus) with the 3 N safety stop, the scripted expert as the
policy and the supervisor's verdicts (a safety stop is a failure). Writes the table to
docs/iiwa-table3.md.

    python -m cep_supervisor.adapters.iiwa_fri.table3 [--attempts 20] [--out docs/iiwa-table3.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cep_supervisor.adapters.camera_skeleton.feed import FaultConfig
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
            config=TaskConfig(skeleton=skeleton),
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    parser.add_argument(
        "--misidentify",
        type=float,
        default=0.0,
        help="the tracker's misidentification rate (per frame), as on the paper's real robot",
    )
    args = parser.parse_args()
    skeleton = FaultConfig(noise=0.02, misidentify=args.misidentify)
    rows, total, won = [], 0, 0
    for tolerance in TOLERANCES:
        for mode in MODES:
            for label, side in SIDES.items():
                scenario = {"mode": mode, "switch_mode": False, "switch_side": False, **side}
                r = attempt_all(tolerance, scenario, args.attempts, args.seed, skeleton)
                total += args.attempts
                won += r["success"]
                rows.append((tolerance, mode, label, r))
                print(f"{tolerance:g} m {mode} {label}: {r['success']}/{args.attempts}", flush=True)
    lines = [
        "| tolerance (m) | mode | worker | success | failure | no verdict | safety stops | "
        "max external force (N) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for tolerance, mode, label, r in rows:
        lines.append(
            f"| {tolerance:g} | {mode} | {label} | {r['success']}/{args.attempts} | "
            f"{r['failure']} | {r['no verdict']} | {r['safety stops']} | {r['max force']:.2f} |"
        )
    lines.append(f"| all | | | {won}/{total} ({won / total:.1%}) | | | | |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
