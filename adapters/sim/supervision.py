"""Where the simulation's samples are judged: the engine in this process, or a supervisor daemon
over Zenoh. Both answer a batch of samples with the same arrays (reward, has_reward, terminate,
hint, correction, corrected) and the fired conditions of each row.

Over Zenoh the simulation is an ordinary agent process of the wire protocol (SPEC 5): each
environment is `cep/<env_base + row>`, its samples the `cep/<env>/state` maps of SPEC 7 fields,
sent lock-step to `cep/<env>/evaluate` (all rows queried together), or as one
`cep/batch/<group>/state` message per tick when a batch group is given.
"""

from __future__ import annotations

import numpy as np

from cep_supervisor import protocol as P
from cep_supervisor.client import SupervisorClient, SupervisorError
from cep_supervisor.engine import Supervisor
from cep_supervisor.feedback import TERMINATE_NAMES, Feedback
from cep_supervisor.model import Model

from .task import HriTask

_TERMINATE_CODES = {name: code for code, name in enumerate(TERMINATE_NAMES)}


class InProcessSupervisor:
    """The engine, in this process, over the task's batch."""

    name = "in-process"

    def __init__(self, model: Model, n_envs: int):
        self.model = model
        self.engine = Supervisor(model, n_envs)

    def judge(self, task: HriTask, rows: np.ndarray | None, reset: bool) -> Feedback:
        fields = task.fields()
        if rows is None:
            return self.engine.step(
                fields, task.step_count, task.episode, task.t, np.full(task.n, reset)
            )
        return self.engine.step(
            {k: v[rows] for k, v in fields.items()},
            task.step_count[rows],
            task.episode[rows],
            task.t[rows],
            np.full(len(rows), reset),
            env=rows,
        )

    def close(self) -> None:
        pass


class WireFeedback:
    """Feedback messages received over Zenoh, as the arrays that `Feedback` holds."""

    def __init__(self, messages: list[dict] | None = None, batch: dict | None = None):
        if batch is not None:
            self.reward = P.decode_native(batch["reward"]).astype(np.float64)
            self.has_reward = P.decode_native(batch["has_reward"]).astype(bool)
            self.hint = P.decode_native(batch["hint"]).astype(np.int8)
            self.correction = P.decode_native(batch["correction"]).astype(np.float64)
            terminate = batch["terminate"]
            self._fired = batch["fired"]
        else:
            messages = messages or []
            self.reward = np.array([m["reward"] for m in messages], dtype=np.float64)
            self.has_reward = np.array([m["has_reward"] for m in messages], dtype=bool)
            self.hint = np.array([m["hint"] for m in messages], dtype=np.int8)
            self.correction = np.array([m["correction"] for m in messages], dtype=np.float64)
            terminate = [m["terminate"] for m in messages]
            self._fired = [m["fired"] for m in messages]
        self.terminate = np.array([_TERMINATE_CODES[t] for t in terminate], dtype=np.int8)
        # the wire carries no mask: a component is corrected where a hint has a magnitude
        self.corrected = (self.hint != 0) & (self.correction != 0)

    def __len__(self) -> int:
        return len(self.reward)

    def fired(self, i: int) -> list[dict]:
        return self._fired[i]


class ZenohSupervisor:
    """A supervisor daemon reached through `SupervisorClient`."""

    name = "zenoh"

    def __init__(
        self,
        client: SupervisorClient,
        *,
        env_base: int = 0,
        group: str | None = None,
        timeout: float = 2.0,
        owns_client: bool = True,
    ):
        self.client = client
        self.env_base = env_base
        self.group = group
        self.timeout = timeout
        self.owns_client = owns_client  # close the client with this supervisor

    def judge(self, task: HriTask, rows: np.ndarray | None, reset: bool) -> WireFeedback:
        rows = np.arange(task.n) if rows is None else np.asarray(rows)
        fields = task.fields()
        if self.group is not None:
            batch = {
                "v": P.VERSION,
                "env": [int(self.env_base + r) for r in rows],
                "episode": P.encode_array(task.episode[rows]),
                "step": P.encode_array(task.step_count[rows]),
                "t": P.encode_array(task.t[rows]),
                "seq": P.encode_array(task.seq[rows]),
                "reset": [reset] * len(rows),
                "action": P.encode_array(task.action[rows]),
                "fields": {k: P.encode_array(v[rows]) for k, v in fields.items()},
            }
            return WireFeedback(batch=self.client.evaluate_batch(self.group, batch, self.timeout))
        states = [state_message(task, int(r), self.env_base + int(r), reset, fields) for r in rows]
        return WireFeedback(messages=self.client.evaluate_many(states, self.timeout))

    def close(self) -> None:
        if self.owns_client:
            self.client.close()


def state_message(task: HriTask, row: int, env: int, reset: bool, fields=None) -> dict:
    """Row `row` of the task as a `cep/<env>/state` map (SPEC 5): numeric arrays in the
    binary form, where NaN is missing data as nil is."""
    fields = task.fields() if fields is None else fields
    return {
        "v": P.VERSION,
        "env": env,
        "episode": int(task.episode[row]),
        "step": int(task.step_count[row]),
        "t": float(task.t[row]),
        "seq": int(task.seq[row]),
        "reset": reset,
        "action": task.action[row].tolist(),
        "fields": {k: P.encode_array(v[row]) for k, v in fields.items()},
    }


__all__ = ["InProcessSupervisor", "SupervisorError", "WireFeedback", "ZenohSupervisor"]
