"""Record a Gymnasium environment's samples as the JSON Lines states `cep-supervisor replay`
reads (one `cep/<env>/state` map a line: env, episode, step, t, seq, reset, action, fields),
with a trained checkpoint's policy or random actions (docs/your-own-task.md).

    python docs/record_states.py --env Reacher-v5 \\
        --fields cep_supervisor.models.examples.reacher_fields:fields \\
        --checkpoint runs/reacher/last.pt --episodes 3 --out reacher.jsonl
    cep-supervisor replay --model examples/reacher reacher.jsonl --out fb.jsonl --rrd reacher.rrd
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cep_supervisor.policies.envcheck import sample_fields
from cep_supervisor.policies.environments import make_env
from cep_supervisor.policies.usercode import load_fields_function


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="a Gymnasium id, e.g. Reacher-v5")
    p.add_argument("--fields", help="MODULE:FUNCTION (default: the env's info['fields'])")
    p.add_argument("--checkpoint", help="a trained agent (cep-supervisor train); default random")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="the JSON Lines file to write")
    args = p.parse_args(argv)
    function = load_fields_function(args.fields) if args.fields else None
    env = make_env(args.env)
    rng = np.random.default_rng(args.seed)
    if args.checkpoint:
        from cep_supervisor.policies.train import load, policy_of

        agent, _, scale = load(args.checkpoint)
        policy = policy_of(agent, scale)

        def act(obs):
            return policy(np.asarray(obs, np.float32)[None])[0]
    else:

        def act(obs):
            return rng.uniform(env.action_space.low, env.action_space.high)

    dt = getattr(env.unwrapped, "dt", None)
    seq = 0
    with open(args.out, "w", encoding="utf-8") as out:

        def write(episode, step, action, obs, info, reset):
            nonlocal seq
            fields = sample_fields(env, obs, info, function)
            line = {
                "v": 1, "env": 0, "episode": episode, "step": step,
                "t": None if dt is None else round(step * dt, 6), "seq": seq, "reset": reset,
                "action": [float(a) for a in action],
                "fields": {k: v.tolist() for k, v in fields.items()},
            }  # fmt: skip
            out.write(json.dumps(line, separators=(",", ":")) + "\n")
            seq += 1

        for episode in range(args.episodes):
            obs, info = env.reset(seed=args.seed + episode)
            write(episode, 0, np.zeros(env.action_space.shape), obs, info, True)
            for step in range(1, 10**6):
                action = np.clip(act(obs), env.action_space.low, env.action_space.high)
                obs, _, terminated, truncated, info = env.step(
                    action.astype(env.action_space.dtype)
                )
                write(episode, step, action, obs, info, False)
                if terminated or truncated:
                    break
    print(f"{seq} states of {args.episodes} episodes in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
