"""What one tick of the engine answers: feedback arrays for the batch, and the events.

The arrays are what an RL loop consumes (reward, has_reward, terminate, hint, correction,
corrected); the per-environment details (which conditions fired, which intervals are active,
the life-cycle events) are kept as masks and turned into Python lists only when asked for, so
the hot path does not pay for what nobody reads. The wire messages made of them are the
service's (`cep_supervisor.service.protocol`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TERMINATE_NAMES = (None, "success", "failure")


@dataclass(frozen=True)
class Event:
    """An interval or observation life-cycle event."""

    env: int  # batch row
    kind: str  # start, end, new, update, pending, continue, cancel
    element: str  # observation, step, situation
    name: str
    episode: int
    step: int
    t: float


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
        shaping=None,
    ):
        self.env = env
        self.episode = episode
        self.step = step
        self.reward = reward  # (N,) float: the consolidated evaluative feedback, plus shaping
        self.has_reward = has_reward  # (N,) bool: False where nothing fired and no shaping
        self.shaping = shaping  # (N,) float: the potentials' part of reward; None: none
        self.terminate = terminate  # (N,) int8: 0 none, 1 success, 2 failure
        self.hint = hint  # (N, A) int8 in {-1, 0, +1}, for the agent's next action
        self.correction = correction  # (N, A) float: hint * magnitude, 0 elsewhere
        self.corrected = corrected  # (N, A) bool: components the correction replaces
        # each a list, or a function that makes it when first asked for (a compiled tick's
        # answers are masks of every condition and event: most ticks never need the list)
        self._fired_source = fired  # [(solution, condition, value, mask)]
        self._active = active  # ([("situation"|"step", name, column)], the columns by it)
        self._events_source = events  # [(kind, element, name, mask, (episode, step, t))]

    @property
    def _fired(self) -> list:
        if callable(self._fired_source):
            self._fired_source = self._fired_source()
        return self._fired_source

    @property
    def _events(self) -> list:
        if callable(self._events_source):
            self._events_source = self._events_source()
        return self._events_source

    @_events.setter
    def _events(self, events) -> None:
        self._events_source = events

    def __len__(self) -> int:
        return len(self.reward)

    def terminate_name(self, i: int) -> str | None:
        return TERMINATE_NAMES[int(self.terminate[i])]

    def fired(self, i: int) -> list[dict]:
        """The conditions that fired for row i, in model order, with the value each gave."""
        return [
            {"solution": sol, "condition": cond, "value": _at(value, i)}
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
        if any(isinstance(value, np.ndarray) for _, _, value, _ in self._fired):
            n = len(self)  # graded values differ from row to row: a list each
            return [self.fired(i) for i in range(n)], np.arange(n)
        return distinct_rows(_matrix([mask for *_, mask in self._fired], len(self)), self.fired)

    def active_lists(self) -> list[dict[str, list[str]]]:
        """`active(i)` for every row, shared likewise between rows with the same intervals."""
        return _expand(*self.active_table())

    def active_table(self) -> tuple[list[dict[str, list[str]]], np.ndarray]:
        """(the distinct `active` maps among the rows, each row's index into them)."""
        keys, state = self._active
        return distinct_rows(_matrix([state[key] for *_, key in keys], len(self)), self.active)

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

    def event_columns(self, skip: tuple[str, ...] = ()):
        """The events as columns, in level order (not grouped by row): (row, kind, element,
        name, episode, step, t) lists, one entry per event, built a kind at a time."""
        rows, kinds, elements, names, episodes, steps, times = [], [], [], [], [], [], []
        for kind, element, name, mask, (episode, step, t) in self._events:
            if kind in skip:
                continue
            idx = np.flatnonzero(mask)
            if not len(idx):
                continue
            k = len(idx)
            rows += idx.tolist()
            kinds += [kind] * k
            elements += [element] * k
            names += [name] * k
            episodes += episode[idx].astype(np.int64).tolist()
            steps += step[idx].astype(np.int64).tolist()
            times += t[idx].astype(np.float64).tolist()
        return rows, kinds, elements, names, episodes, steps, times

    def apply(self, action: np.ndarray, low, high) -> np.ndarray:
        """The action to execute: each corrected component replaced, clipped to the bounds."""
        return apply_correction(action, self.corrected, self.correction, low, high)


def _at(value, i: int) -> float:
    """A fired value of row i: a number, or a graded value's entry."""
    return float(value[i]) if isinstance(value, np.ndarray) else value


def apply_correction(action, corrected, correction, low, high) -> np.ndarray:
    """The agent's action with each corrected component replaced by its correction, clipped to
    the action bounds (docs/language.md, "Corrections")."""
    executed = np.where(corrected, correction, np.asarray(action, dtype=np.float64))
    return np.clip(executed, low, high)


def _matrix(masks: list, n: int) -> np.ndarray:
    """Per-column masks of n rows as one (n, columns) bool matrix."""
    return np.column_stack(masks).astype(bool) if masks else np.zeros((n, 0), dtype=bool)


def distinct_rows(masks: np.ndarray, build) -> tuple[list, np.ndarray]:
    """(build(i) of one row i of each distinct row of the (n, k) bool matrix `masks`, each
    row's index into that list): the rows' bits packed into one key a row, so that finding
    the distinct ones is one sort however many columns there are."""
    n, width = masks.shape
    if n <= 1 or not width:
        return ([build(0)] if n else []), np.zeros(n, dtype=np.intp)
    packed = np.packbits(masks, axis=1)
    if packed.shape[1] <= 8:  # (up to 64 columns: one uint64 a row)
        keys = np.zeros((n, 8), dtype=np.uint8)
        keys[:, : packed.shape[1]] = packed
        keys = keys.view(np.uint64).ravel()
    else:
        keys = np.ascontiguousarray(packed).view(np.dtype((np.void, packed.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return [build(i) for i in first.tolist()], inverse.ravel()


def _expand(distinct: list, index: np.ndarray) -> list:
    """Row i's value, distinct[index[i]], for every row (the rows share the objects)."""
    return [distinct[i] for i in index.tolist()]
