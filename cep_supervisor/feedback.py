"""What one tick of the engine answers: feedback arrays for the batch, and the events.

The arrays are what an RL loop consumes (reward, has_reward, terminate, hint, correction); the
per-environment details (which conditions fired, which intervals are active, the lifecycle
events) are kept as masks and turned into Python lists only when asked for, so the hot path does
not pay for what nobody reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TERMINATE_NAMES = (None, "success", "failure")


@dataclass(frozen=True)
class Event:
    """An interval or observation lifecycle event (SPEC 5, `cep/<env>/events`)."""

    env: int  # batch row
    kind: str  # start, end, new, update, pending, continue, cancel
    element: str  # observation, step, situation
    name: str
    episode: int
    step: int
    t: float

    def to_message(self) -> dict:
        return {
            "v": 1,
            "kind": self.kind,
            "element": self.element,
            "name": self.name,
            "episode": self.episode,
            "step": self.step,
            "t": self.t,
        }


class Feedback:
    """Feedback for a batch of N samples; row i answers the i-th sample of the batch."""

    def __init__(
        self,
        *,
        env,
        episode,
        step,
        reward,
        has_reward,
        terminate,
        hint,
        correction,
        corrected,
        fired,
        active,
        events,
    ):
        self.env = env
        self.episode = episode
        self.step = step
        self.reward = reward  # (N,) float: the consolidated evaluative feedback
        self.has_reward = has_reward  # (N,) bool: False where nothing fired
        self.terminate = terminate  # (N,) int8: 0 none, 1 success, 2 failure
        self.hint = hint  # (N, A) int8 in {-1, 0, +1}, for the agent's next action
        self.correction = correction  # (N, A) float: hint * magnitude, 0 elsewhere
        self.corrected = corrected  # (N, A) bool: components the correction replaces
        self._fired = fired  # [(solution, condition, value, mask)]
        self._active = active  # ([("situation"|"step", name, state key)], the tick's state)
        self._events = events  # [(kind, element, name, mask, (episode, step, t))]

    def __len__(self) -> int:
        return len(self.reward)

    def terminate_name(self, i: int) -> str | None:
        return TERMINATE_NAMES[int(self.terminate[i])]

    def fired(self, i: int) -> list[dict]:
        """The conditions that fired for row i, in model order."""
        return [
            {"solution": sol, "condition": cond, "value": value}
            for sol, cond, value, mask in self._fired
            if mask[i]
        ]

    def active(self, i: int) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {"situations": [], "steps": []}
        keys, state = self._active
        for kind, name, key in keys:
            if state[key][i]:
                out["situations" if kind == "situation" else "steps"].append(name)
        return out

    def fired_lists(self) -> list[list[dict]]:
        """`fired(i)` for every row: rows with the same conditions fired share one list (built
        once per distinct combination, whatever the number of rows)."""
        return _expand(*self.fired_table())

    def fired_table(self) -> tuple[list[list[dict]], np.ndarray]:
        """(the distinct `fired` lists among the rows, each row's index into them): what
        `fired_lists` expands, and what an encoder packs once per distinct list."""
        entries = [
            {"solution": sol, "condition": cond, "value": value}
            for sol, cond, value, _ in self._fired
        ]
        return _distinct(
            [mask for *_, mask in self._fired],
            entries,
            len(self),
            lambda chosen: [dict(e) for e in chosen],
            [],
        )

    def active_lists(self) -> list[dict[str, list[str]]]:
        """`active(i)` for every row, shared likewise between rows with the same intervals."""
        return _expand(*self.active_table())

    def active_table(self) -> tuple[list[dict[str, list[str]]], np.ndarray]:
        """(the distinct `active` maps among the rows, each row's index into them)."""
        keys, state = self._active

        def build(chosen):
            return {
                "situations": [n for k, n in chosen if k == "situation"],
                "steps": [n for k, n in chosen if k == "step"],
            }

        return _distinct(
            [state[key] for *_, key in keys],
            [(k, n) for k, n, _ in keys],
            len(self),
            build,
            {"situations": [], "steps": []},
        )

    def events(self, skip: tuple[str, ...] = ()) -> list[Event]:
        """The events of this tick (but those of the kinds in `skip`), grouped by row, in the
        order the levels produced them."""
        out = []
        for kind, element, name, mask, (episode, step, t) in self._events:
            if kind in skip:
                continue
            for i in np.flatnonzero(mask):
                out.append(
                    Event(int(i), kind, element, name, int(episode[i]), int(step[i]), float(t[i]))
                )
        out.sort(key=lambda e: e.env)  # stable: keeps the level order within a row
        return out

    def _event_rows(self, env_ids, skip: tuple[str, ...]) -> tuple[list[int], list[dict]]:
        """The `events` messages of SPEC 5 (each with its row's id from `env_ids`) and their
        rows, in level order: one list comprehension per kind of event, not an Event each."""
        rows, out = [], []
        for kind, element, name, mask, (episode, step, t) in self._events:
            if kind in skip:
                continue
            idx = np.flatnonzero(mask)
            if not len(idx):
                continue
            rows += idx.tolist()
            columns = (
                episode[idx].astype(np.int64).tolist(),
                step[idx].astype(np.int64).tolist(),
                t[idx].astype(np.float64).tolist(),
                map(env_ids.__getitem__, idx.tolist()),
            )
            out += [
                {"v": 1, "kind": kind, "element": element, "name": name, "episode": ep,
                 "step": st, "t": at, "env": env}
                for ep, st, at, env in zip(*columns, strict=True)
            ]  # fmt: skip
        return rows, out

    def event_messages(self, env_ids, skip: tuple[str, ...] = ()) -> list[dict]:
        """`events()` as the `events` messages of SPEC 5, each with its row's id from
        `env_ids`: what the daemon publishes for a batch, without an Event per event."""
        rows, out = self._event_rows(env_ids, skip)
        if not rows:
            return out
        order = np.argsort(np.array(rows), kind="stable")  # by row, like events()
        return [out[k] for k in order.tolist()]

    def event_lists(self, env_ids, skip: tuple[str, ...] = ()) -> list[list[dict]]:
        """`event_messages` split by row: row i's events, in the order `events()` gives."""
        per_row: list[list[dict]] = [[] for _ in range(len(self))]
        for row, message in zip(*self._event_rows(env_ids, skip), strict=True):
            per_row[row].append(message)
        return per_row

    def apply(self, action: np.ndarray, low, high) -> np.ndarray:
        """The action to execute: each corrected component replaced, clipped to the bounds."""
        return apply_correction(action, self.corrected, self.correction, low, high)

    def message(self, i: int, seq=None, env=None) -> dict:
        """Row i as the `cep/<env>/feedback` map of SPEC 5 (also the replay JSONL line)."""
        return {
            "v": 1,
            "env": int(self.env[i]) if env is None else env,
            "episode": int(self.episode[i]),
            "step": int(self.step[i]),
            "seq": seq,
            "reward": float(self.reward[i]),
            "has_reward": bool(self.has_reward[i]),
            "terminate": self.terminate_name(i),
            "hint": [int(h) for h in self.hint[i]],
            "correction": [float(c) for c in self.correction[i]],
            "fired": self.fired(i),
            "active": self.active(i),
        }

    def messages(self, seq: list, env: list) -> list[dict]:
        """`message(i, seq[i], env[i])` for every row, built from whole columns (the lists of
        fired conditions and active intervals row by row for a few rows, where sharing them
        between rows costs more than it saves)."""
        n = len(self)
        few = n < 16
        columns = (
            env,
            self.episode.astype(np.int64).tolist(),
            self.step.astype(np.int64).tolist(),
            seq,
            self.reward.astype(np.float64).tolist(),
            self.has_reward.astype(bool).tolist(),
            [TERMINATE_NAMES[code] for code in self.terminate.tolist()],
            self.hint.astype(np.int64).tolist(),
            self.correction.astype(np.float64).tolist(),
            [self.fired(i) for i in range(n)] if few else self.fired_lists(),
            [self.active(i) for i in range(n)] if few else self.active_lists(),
        )
        return [
            {"v": 1, "env": e, "episode": ep, "step": st, "seq": s, "reward": r,
             "has_reward": h, "terminate": term, "hint": hi, "correction": c, "fired": f,
             "active": a}
            for e, ep, st, s, r, h, term, hi, c, f, a in zip(*columns, strict=True)
        ]  # fmt: skip


def apply_correction(action, corrected, correction, low, high) -> np.ndarray:
    """SPEC 4.2: the agent's action with each corrected component replaced by its correction,
    clipped to the action bounds."""
    executed = np.where(corrected, correction, np.asarray(action, dtype=np.float64))
    return np.clip(executed, low, high)


def _distinct(masks: list[np.ndarray], items: list, n: int, build, empty):
    """(build(the items whose mask is set) for each distinct combination of masks among the
    rows, each row's index into that list): built once per combination (a row's combination:
    its mask bits, 62 to an int64), whatever the number of rows."""
    if not masks:
        return [empty], np.zeros(n, dtype=np.intp)
    codes = np.zeros((n, (len(masks) + 61) // 62), dtype=np.int64)
    for bit, mask in enumerate(masks):
        codes[:, bit // 62] |= np.asarray(mask, dtype=np.int64) << (bit % 62)
    if codes.shape[1] == 1:
        combos, inverse = np.unique(codes[:, 0], return_inverse=True)
        combos = combos[:, None]
    else:
        combos, inverse = np.unique(codes, axis=0, return_inverse=True)
    built = [
        build([item for bit, item in enumerate(items) if (int(combo[bit // 62]) >> (bit % 62)) & 1])
        for combo in combos
    ]
    return built, inverse.ravel()


def _expand(distinct: list, index: np.ndarray) -> list:
    """Row i's value, distinct[index[i]], for every row (the rows share the objects)."""
    return [distinct[i] for i in index.tolist()]
