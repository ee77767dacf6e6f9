"""Random models and random streams, for tests that hold two evaluations of the same model to
the same answers (executors, batches, refactorings).

`random_model(rng)` writes the text of a model with random property expressions over scalar,
vector and point-set fields, steps and situations with random start/general/end constraints
(properties, Allen relations, Duration, interval points), solutions with conditions (reward,
penalty, modes, terminate, trajectory constraints) and corrections (magnitude 0 among them).
`random_stream(rng, ...)` makes the ticks of a batch of environments: random walks with
missing data (NaN, a field left out), resets, new episodes and a random subset of the
environments per tick.
"""

from __future__ import annotations

import numpy as np

FIELDS = {"a": [], "b": [], "c": [], "d": [], "v": [3], "pts": [4, 3]}

_PROPERTIES = [
    "a",
    "b * 2 - c",
    "abs(c - a)",
    "v[0]",
    "v[2] + a",
    "norm(v)",
    "norm(v[0:2])",
    "lag(a, 2)",
    "a - first(a)",
    "b - lag(b, 1)",
    "min_distance(pts, v)",
    "nearest(pts, v)[1]",
    "clip(b, -0.5, 0.5)",
    "max(a, b, 0.1)",
    "min(a, c)",
    "sqrt(d)",
    "a / b",
    "isfinite(d)",
    "step * dt",
    "t",
    "-(a + 1) * 0.5",
    "[a, b][1]",
]
_OPS = ["<", "<=", ">", ">=", "==", "!="]
_RELATIONS = ["before", "meets", "overlaps", "starts", "during", "finishes", "equals", "after",
              "met-by", "overlapped-by", "started-by", "contains", "finished-by"]  # fmt: skip


def _comparison(rng, props: list[str]) -> str:
    prop = props[rng.integers(len(props))]
    op = _OPS[rng.integers(len(_OPS))]
    # thresholds on the grid the fields' values take half the time: equality is common
    return f"o.{prop} {op} {float(rng.integers(-4, 5)) / 2}"


def _constraint(rng, props, intervals: list[str], depth: int = 0, seconds=True) -> str:
    """A random constraint over o's properties and (if any) interval instances."""
    roll = rng.random()
    if depth < 2 and roll < 0.25:
        op = "AND" if rng.random() < 0.5 else "OR"
        left = _constraint(rng, props, intervals, depth + 1, seconds)
        right = _constraint(rng, props, intervals, depth + 1, seconds)
        return f"({left} {op} {right})"
    if depth < 2 and roll < 0.32:
        return f"NOT ({_constraint(rng, props, intervals, depth + 1, seconds)})"
    if intervals and roll < 0.5:
        x = intervals[rng.integers(len(intervals))]
        y = intervals[rng.integers(len(intervals))]
        kind = rng.integers(5 if seconds else 4)
        if kind == 0:
            return f"{x} [{_RELATIONS[rng.integers(len(_RELATIONS))]}] {y}"
        if kind == 1:
            return f"Duration({x}) {_OPS[rng.integers(4)]} {int(rng.integers(1, 6))}"
        if kind == 2:
            return f"{x}.End {_OPS[rng.integers(4)]} {y}.Start + {int(rng.integers(0, 3))}"
        if kind == 3:
            return f"Duration({x}.Start, {y}.End) > {int(rng.integers(0, 4))}"
        return f"Duration({x}) >= {rng.uniform(0, 0.4):.2f} s"
    return _comparison(rng, props)


def random_model(
    rng: np.random.Generator,
    *,
    trajectories=True,
    previous=True,
    zero_magnitude=True,
    graded=True,
    shaping=False,
) -> str:
    """The text of a random, valid model (`previous`: steps and situations may read
    intervals, as of the previous tick; `shaping`: potentials, of the model and of some
    solutions, over properties that may be unknown)."""
    n_props = int(rng.integers(2, 6))
    chosen = [_PROPERTIES[i] for i in rng.choice(len(_PROPERTIES), n_props, replace=False)]
    props = [f"P{i}" for i in range(n_props)]
    lines = [
        "[model]",
        'name = "random"',
        "dt = 0.1",
    ]
    if shaping:
        lines.append(f"gamma = {float(rng.choice([1.0, 0.99, 0.9]))}")
        if rng.random() < 0.6:
            lines.append('instances = { o = "O" }')
            lines.append(f'shaping = "{_potential(rng, props)}"')
    lines += [
        "",
        "[action]",
        'names = ["u", "w", "z"]',
        "low = [-1.0, -1.0, -1.0]",
        "high = [1.0, 1.0, 1.0]",
        "",
        "[fields]",
        *(f"{k} = {v}" for k, v in FIELDS.items()),
        "",
        "[observations.O]",
    ]
    if rng.random() < 0.6:
        lines.append('present = "isfinite(a)"')
        lines.append(f"pending = {int(rng.integers(0, 3))}")
    lines.append("[observations.O.properties]")
    lines += [f'{p} = "{e}"' for p, e in zip(props, chosen, strict=True)]
    lines += ["", "[observations.T]", 'fuzzy = "v"', f"epsilon = {rng.uniform(0, 0.05):.3f}", ""]
    steps = [f"S{i}" for i in range(int(rng.integers(1, 4)))]
    situations = [f"A{i}" for i in range(int(rng.integers(1, 3)))]
    refs = {f"s{i}": f"STEPS::{s}" for i, s in enumerate(steps)}
    refs.update({f"x{i}": f"SITUATIONS::{s}" for i, s in enumerate(situations)})
    for kind, names in (("steps", steps), ("situations", situations)):
        for name in names:
            lines.append(f"[{kind}.{name}]")
            inst = {"o": "O"}
            if previous and rng.random() < 0.4:  # level II reads intervals as of the previous tick
                pick = list(refs)[int(rng.integers(len(refs)))]
                inst[pick] = refs[pick]
            lines.append(
                "instances = { " + ", ".join(f'{k} = "{v}"' for k, v in inst.items()) + " }"
            )
            intervals = [k for k in inst if k != "o"]
            for part, p in (("start", 0.4), ("general", 0.8), ("end", 0.3)):
                if rng.random() < p:
                    lines.append(f'{part} = "{_constraint(rng, props, intervals)}"')
            lines.append("")
    pairs = [(x, s) for x in situations for s in steps]
    rng.shuffle(pairs)
    values = [1.0, 2.0, 5.0, 0.5]
    for x, s in pairs[: int(rng.integers(1, len(pairs) + 1))]:
        lines += ["[[solutions]]", f'situation = "{x}"', f'step = "{s}"']
        inst = {"o": "O", "e": f"STEPS::{s}", "y": f"SITUATIONS::{x}", "tr": "FUZZY::T"}
        lines.append("instances = { " + ", ".join(f'{k} = "{v}"' for k, v in inst.items()) + " }")
        if shaping and rng.random() < 0.5:  # counts only while the solution is active
            lines.append(f'shaping = "{_potential(rng, props)}"')
        for k in range(int(rng.integers(0, 4))):
            lines.append("  [[solutions.conditions]]")
            lines.append(f'  name = "c{k}"')
            if trajectories and rng.random() < 0.2:
                arc = f"tr.Arc({rng.choice(['<', '>'])}{rng.uniform(-90, 90):.1f}, <10.0, <5.0)"
                constraint = arc if rng.random() < 0.5 else arc + ".Fuzzy(" + ", ".join(
                    [">=0.0"] * 25 + [">=10.0 AND <=100.0"]
                ) + ")"  # fmt: skip
            else:
                constraint = _constraint(rng, props, ["e", "y"], seconds=True)
            lines.append(f'  constraint = "{constraint}"')
            kinds = rng.integers(3)
            for key, wanted, sign in (("reward", (0, 2), 1), ("penalty", (1, 2), -1)):
                if kinds not in wanted:
                    continue
                if graded and rng.random() < 0.25:  # an expression: graded feedback
                    prop = props[rng.integers(len(props))]
                    lines.append(f'  {key} = "{sign} * (abs(o.{prop}) + 0.5)"')
                else:
                    lines.append(f"  {key} = {sign * abs(values[rng.integers(len(values))])}")
            if rng.random() < 0.3:
                lines.append('  mode = "once"')
            if rng.random() < 0.15:
                lines.append(f'  terminate = "{rng.choice(["success", "failure"])}"')
        for k in range(int(rng.integers(0, 3))):
            lines.append("  [[solutions.corrections]]")
            lines.append(f'  name = "k{k}"')
            lines.append(f'  when = "{_constraint(rng, props, [], seconds=False)}"')
            lines.append(f"  for = {int(rng.integers(1, 4))}")
            comps = [c for c in ("u", "w", "z") if rng.random() < 0.6] or ["u"]
            hint = ", ".join(f"{c} = {int(rng.choice([-1, 1]))}" for c in comps)
            lines.append(f"  hint = {{ {hint} }}")
            mags = [c for c in comps if rng.random() < 0.7]
            if mags:
                sizes = [0.0, 0.1, 0.5] if zero_magnitude else [0.1, 0.5]
                mag = ", ".join(f"{c} = {float(rng.choice(sizes))}" for c in mags)
                lines.append(f"  magnitude = {{ {mag} }}")
        lines.append("")
    return "\n".join(lines)


def _potential(rng: np.random.Generator, props: list[str]) -> str:
    """A potential over the properties of `o` (unknown where they are)."""
    a, b = (props[int(rng.integers(len(props)))] for _ in range(2))
    return f"{rng.uniform(-3, 3):.2f} * o.{a} - abs(o.{b})"


def random_stream(rng: np.random.Generator, n_envs: int, ticks: int):
    """[(env rows, fields, step, episode, t, reset)] for `ticks` ticks of `n_envs`
    environments: each tick a random subset of them (in increasing order or not)."""
    a = rng.normal(0, 0.5, n_envs)
    v = rng.normal(0, 0.3, (n_envs, 3))
    step = np.zeros(n_envs, dtype=np.int64)
    episode = np.zeros(n_envs, dtype=np.int64)
    clock = np.zeros(n_envs)
    pts = rng.normal(0, 1, (n_envs, 4, 3))
    out = []
    for _ in range(ticks):
        if rng.random() < 0.2:
            rows = np.flatnonzero(rng.random(n_envs) < 0.6)
            if not len(rows):
                rows = np.array([int(rng.integers(n_envs))])
            if rng.random() < 0.5:
                rows = rng.permutation(rows)
        else:
            rows = np.arange(n_envs)
        k = len(rows)
        new_episode = rng.random(k) < 0.03
        episode[rows] += new_episode
        step[rows] = np.where(new_episode, 0, step[rows])
        reset = (rng.random(k) < 0.02) | (step[rows] == 0)
        a[rows] += rng.normal(0, 0.3, k)
        v[rows] += rng.normal(0, 0.05, (k, 3)) + 0.02
        clock[rows] += rng.uniform(0.05, 0.15, k)
        on_grid = rng.random(k) < 0.5  # values on the thresholds' grid of 0.5 (ties)
        fields = {
            "a": np.where(
                rng.random(k) < 0.08, np.nan, np.where(on_grid, np.round(2 * a[rows]) / 2, a[rows])
            ),
            "b": np.where(on_grid, rng.integers(-4, 5, k) / 2, rng.normal(0, 1, k)),
            "c": np.round(rng.normal(0, 1, k) * 2) / 2,
            "d": np.where(rng.random(k) < 0.1, -1.0, rng.uniform(0, 2, k)),
            "v": np.where(rng.random((k, 1)) < 0.05, np.nan, v[rows]),
            "pts": np.where(rng.random((k, 4, 1)) < 0.1, np.nan, pts[rows]),
        }
        if rng.random() < 0.05:
            del fields["c"]  # a field left out of a tick: missing data
        t = None if rng.random() < 0.3 else clock[rows].copy()
        out.append((rows, fields, step[rows].copy(), episode[rows].copy(), t, reset))
        step[rows] += 1
    return out
