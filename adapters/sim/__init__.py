"""MuJoCo simulation of the HRI disassembly task (docs/simulation.md) with the Gymnasium API.
Importing `cep_supervisor` registers the environments (with Gymnasium installed):

    import gymnasium as gym
    import cep_supervisor  # noqa: F401
    env = gym.make("cep_supervisor/HriDisassembly-v0", corrective=True)
    envs = gym.make_vec("cep_supervisor/HriDisassembly-v0", num_envs=8,
                        vectorization_mode="vector_entry_point")

Modules: `scene` (the MJCF model), `physics` (N MuJoCo scenes and the compliant controller),
`worker` (the kinematic worker and its COCO-17 keypoints), `task` (sample fields and
observations), `supervision` (the engine in process, or a daemon over Zenoh), `env` (the
Gymnasium environments), `controllers` (scripted expert, random policy), `agent` (running
episodes from the command line), `scripted` (kinematic episodes as state messages, without
physics), `world_view` (the task's world in the timeline).
"""

from cep_supervisor import HRI_ENV_ID as ENV_ID

__all__ = ["ENV_ID"]
