"""The `final_obs` and `final_info` entries that a Gymnasium vector environment (autoreset in
the same step) reports for the rows whose episode ended, with the conditions that fired on
their last supervised tick; shared by the HRI environment and `SupervisorVectorEnv`."""

from __future__ import annotations

import numpy as np


def add_final_info(infos: dict, obs: np.ndarray, fb, done: np.ndarray) -> dict:
    """Put the ended rows' (`done`, indices) last observations and a copy of this tick's
    `infos`, with `fired` (the row's fired conditions, from the feedback `fb`), into `infos`;
    return that `final_info`, for the caller's own keys."""
    n = len(obs)
    final_obs = np.full(n, None, dtype=object)
    fired = np.full(n, None, dtype=object)
    for i in done.tolist():  # the ended rows only: each a list of dicts for the agent's loop
        final_obs[i] = obs[i].copy()
        fired[i] = fb.fired(i)
    mask = np.zeros(n, dtype=bool)
    mask[done] = True
    final_info = {k: v.copy() for k, v in infos.items()}
    final_info["fired"] = fired
    infos["final_obs"], infos["_final_obs"] = final_obs, mask
    infos["final_info"], infos["_final_info"] = final_info, mask.copy()
    return final_info
