"""Whether a user's Gymnasium environment fits a model, checked before anything is trained: its
action space against the model's `[action]`, and its samples' fields (from `info["fields"]`
or the user's fields function, which `usercode.py` finds) against the fields the model reads.

Each problem is a `ValueError` whose message says what is wrong and where (docs/your-own-task.md
shows the contract from the user's side).
"""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np

from cep_supervisor.lang import Model

from .usercode import FieldsFunction


def model_fields(model: Model) -> dict[str, tuple | None]:
    """The fields the model's observations read, with their declared shapes (None where the
    model has no `[fields]` table to say)."""
    if model.fields is not None:
        return dict(model.fields)
    from cep_supervisor.engine import build_plan

    seen: dict[str, tuple | None] = dict.fromkeys(build_plan(model).fields_read)
    for obs in model.observations.values():
        if obs.fuzzy_field is not None:
            seen[obs.fuzzy_field] = (3,)
    return seen


def check_action_space(model: Model, space: gym.Space, where: str) -> None:
    """The environment's actions are the model's: a Box of as many components as `[action]`
    names, whose bounds hold the model's (a correction the environment would clip is not the
    one the model gives). Bounds within the space's are fine: they bound the corrections
    only."""
    names = model.action_names
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"{where}: the action space is {space}; the supervisor corrects continuous actions: "
            "a one-dimensional Box"
        )
    if space.shape[0] != len(names):
        raise ValueError(
            f"{where}: the action space has {space.shape[0]} components, the model's [action] "
            f"names {len(names)} ({', '.join(names)}) ({model.source}): give [action] one name "
            "per component, in the environment's order"
        )
    low, high = np.asarray(model.action_low, float), np.asarray(model.action_high, float)
    slack = 1e-6 * np.maximum(1.0, np.abs(space.high - space.low))
    outside = np.flatnonzero((low < space.low - slack) | (high > space.high + slack))
    if len(outside):
        i = int(outside[0])
        raise ValueError(
            f"{where}: the model's [action] bounds of {names[i]!r} are [{low[i]:g}, {high[i]:g}], "
            f"outside the environment's [{float(space.low[i]):g}, {float(space.high[i]):g}] "
            f"({model.source}): set [action] low = {_list(space.low)}, high = "
            f"{_list(space.high)} (or narrower, to bound the corrections)"
        )


def check_discount(model: Model, gamma: float) -> None:
    """A model's shaping assumes the agent's discount: shaping with another leaves the
    optimal policy unchanged no more (docs/language.md, "Shaping")."""
    for _, shaping in model.potentials():
        if shaping.gamma != gamma:
            raise ValueError(
                f"the model's shaping ({model.source}) assumes gamma = {shaping.gamma!r}, the "
                f"agent discounts with {gamma!r}: give the model gamma = {gamma!r}, or the "
                f"agent --set gamma={shaping.gamma!r}"
            )


def check_observation_space(space: gym.Space, where: str) -> None:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"{where}: the observation space is {space}; the agents take a one-dimensional Box "
            "(flatten it with gymnasium.wrappers.FlattenObservation)"
        )


def sample_fields(
    env: gym.Env, obs, info: dict, function: FieldsFunction | None, key: str = "fields"
) -> dict[str, np.ndarray]:
    """One sample's fields: the environment's `info[key]` where it puts them there, else the
    fields function's; as float64 arrays."""
    if function is None:
        raw = info.get(key)
        if raw is None:
            raise ValueError(
                f"the environment gave no info[{key!r}] with the sample's fields: make it put "
                "them there, or give a fields function (--fields MODULE:FUNCTION)"
            )
        source = f"info[{key!r}]"
    else:
        raw = function(env, obs, info)
        source = f"the fields function {getattr(function, '__qualname__', function)!r}"
    if not isinstance(raw, Mapping):
        raise ValueError(
            f"{source} returned a {type(raw).__name__}, not a mapping of name to value"
        )
    out = {}
    for name, value in raw.items():
        try:
            out[name] = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"{source}: field {name!r} is {value!r}, not a number or an array of numbers"
            ) from None
    return out


def check_fields(model: Model, fields: Mapping[str, np.ndarray], where: str) -> None:
    """Every field the model reads is in the sample, of the shape the model declares."""
    wanted = model_fields(model)
    missing = [name for name in wanted if name not in fields]
    if missing:
        raise ValueError(
            f"{where}: the sample lacks the field(s) {', '.join(map(repr, missing))} that the "
            f"model ({model.source}) reads; it has: {', '.join(sorted(fields)) or 'none'}"
        )
    for name, shape in wanted.items():
        got = np.shape(fields[name])
        if shape is not None and got != tuple(shape):
            raise ValueError(
                f"{where}: field {name!r} has shape {list(got)}, the model ({model.source}) "
                f"declares {list(shape)}"
            )


def _list(values) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"
