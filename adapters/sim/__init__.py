"""MuJoCo simulation of the HRI disassembly task (SPEC 7, paper section 5) with the Gymnasium
API. Importing this package registers the environments:

    import gymnasium as gym
    import cep_supervisor.adapters.sim  # noqa: F401
    env = gym.make("cep_supervisor/HriDisassembly-v0", corrective=True)
    envs = gym.make_vec("cep_supervisor/HriDisassembly-v0", num_envs=8,
                        vectorization_mode="vector_entry_point")

Modules: `scene` (the MJCF model), `physics` (N MuJoCo scenes and the compliant controller),
`worker` (the kinematic worker and its COCO-17 keypoints), `task` (sample fields and
observations), `supervision` (the engine in process, or a daemon over Zenoh), `env` (the
Gymnasium environments), `controllers` (scripted expert, random policy), `agent` (running
episodes from the command line).
"""

import gymnasium as gym

ENV_ID = "cep_supervisor/HriDisassembly-v0"

if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="cep_supervisor.adapters.sim.env:HriDisassemblyEnv",
        vector_entry_point="cep_supervisor.adapters.sim.env:HriDisassemblyVectorEnv",
        disable_env_checker=False,
    )
