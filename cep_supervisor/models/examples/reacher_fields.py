"""The sample fields of Gymnasium's Reacher-v5 for the example model `reacher.toml`: where the
fingertip and the target are, and the arm's joint angles and speeds, read from the MuJoCo state
right after each step (docs/your-own-task.md).

    cep-supervisor train --env Reacher-v5 --model examples/reacher \\
        --fields cep_supervisor.models.examples.reacher_fields:fields
"""

from __future__ import annotations

import numpy as np


def fields(env, obs, info) -> dict[str, np.ndarray]:
    """`FUNCTION(env, obs, info)`: `env` as `gymnasium.make("Reacher-v5")` made it."""
    reacher = env.unwrapped
    data = reacher.data
    return {
        "fingertip": reacher.get_body_com("fingertip").copy(),  # metres; z is constant
        "target": reacher.get_body_com("target").copy(),
        "joints": data.qpos[:2].copy(),  # shoulder, elbow (radians)
        "joint_speed": data.qvel[:2].copy(),  # radians per second
    }
