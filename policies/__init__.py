"""SAC, DDPG and PPO that learn from the supervisor's feedback (docs/policies.md), installed
as `cep_supervisor.policies`.

Modules: `networks` (two hidden layers, 128 and 64), `buffer` (the replay buffer of executed
actions and hints), `sac`, `ddpg`, `ppo` (one readable module per agent), `modes` (evaluative,
corrective, hint-gradient, decay, corrective-imitation), `terms` (the actor-loss terms of hints
and imitation), `presets` (the paper's hyperparameters and a CPU preset),
`train` (the loop, evaluation, checkpoints, CSV), `wrapper` (the supervisor around any
Gymnasium environment, one or N of them), `environments` (the HRI simulation or a user's own
Gymnasium environment for the loop), `envcheck` (whether a user's environment fits its model),
`sb3` (Stable-Baselines3's replay buffer of executed actions).
"""
