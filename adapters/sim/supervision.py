"""Where the simulation's samples are judged: the engine in this process, or a supervisor daemon
over Zenoh. Both answer a batch of samples with the same arrays (reward, has_reward, terminate,
hint, correction, corrected) and the fired conditions of each row.

Over Zenoh the simulation is an ordinary agent process of the wire protocol: each
environment is `cep/<env_base + row>` (or `cep/<env_prefix><row>`), its samples the
`cep/<env>/state` maps of the task's fields,
sent lock-step to `cep/<env>/evaluate` (all rows queried together), or as one
`cep/batch/<group>/state` message per tick when a batch group is given.
"""

from __future__ import annotations

import numpy as np

from cep_supervisor.engine import Feedback, Supervisor
from cep_supervisor.lang import Model
from cep_supervisor.service import protocol as P
from cep_supervisor.service.client import SupervisorClient, SupervisorError
from cep_supervisor.service.documents import FeedbackColumns

from .task import HriTask


class InProcessSupervisor:
    """The engine, in this process, over the task's batch."""

    name = "in-process"

    def __init__(self, model: Model, n_envs: int, backend: str | None = None):
        self.model = model
        self.engine = Supervisor(model, n_envs, backend=backend)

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


class ZenohSupervisor:
    """A supervisor daemon reached through `SupervisorClient`."""

    name = "zenoh"

    def __init__(
        self,
        client: SupervisorClient,
        *,
        env_base: int = 0,
        env_prefix: str | None = None,
        group: str | None = None,
        timeout: float = 2.0,
        owns_client: bool = True,
    ):
        self.client = client
        self.env_base = env_base
        self.env_prefix = env_prefix  # environments named "<prefix><row>" rather than numbered
        self.group = group
        self.timeout = timeout
        self.owns_client = owns_client  # close the client with this supervisor

    def judge(self, task: HriTask, rows: np.ndarray | None, reset: bool) -> FeedbackColumns:
        rows = np.arange(task.n) if rows is None else np.asarray(rows)
        fields = task.fields()
        if self.group is not None:
            batch = P.batch_state_message(
                [self.env_id(r) for r in rows], task.episode[rows],
                task.step_count[rows], task.seq[rows], {k: v[rows] for k, v in fields.items()},
                t=task.t[rows], action=task.action[rows], reset=reset,
            )  # fmt: skip
            answer = self.client.evaluate_batch(self.group, batch, self.timeout)
            return FeedbackColumns(batch=answer)
        states = [state_message(task, int(r), self.env_id(r), reset, fields) for r in rows]
        return FeedbackColumns(messages=self.client.evaluate_many(states, self.timeout))

    def env_id(self, row) -> int | str:
        """The wire id of a row's environment."""
        if self.env_prefix is not None:
            return f"{self.env_prefix}{int(row)}"
        return int(self.env_base + row)

    def close(self) -> None:
        if self.owns_client:
            self.client.close()


def state_message(task: HriTask, row: int, env: int, reset: bool, fields=None) -> dict:
    """Row `row` of the task as a `cep/<env>/state` map."""
    fields = task.fields() if fields is None else fields
    return P.state_message(
        env, task.episode[row], task.step_count[row], task.seq[row],
        {k: v[row] for k, v in fields.items()},
        t=task.t[row], action=task.action[row], reset=reset,
    )  # fmt: skip


__all__ = ["InProcessSupervisor", "SupervisorError", "ZenohSupervisor"]
