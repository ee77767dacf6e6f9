"""Engine throughput on the HRI model: env-ticks per second for N = 1, 64 and 4096, on both
executors (numpy, compiled).

Beside them, in the same run and on the same samples:
- floor: the same reward rules written by hand in vectorised numpy (bench/hri_floor.py), whose
  rewards, terminations and hints must equal each executor's;
- rtamt: RTAMT discrete-time online monitors, one per environment, evaluating the HRI property
  constraints (what a user would otherwise reach for; N = 1 and 64 only).

Targets (docs/performance.md): the compiled executor's median tick at most 10 us at N = 1 and at
least 5x RTAMT's env-ticks/s; at N = 4096 at least 5x the floor's, the Approach (trajectory)
conditions on. Timings are medians over the ticks of a run, the best of several runs (the
machine's noise only adds time); the executors and the floor take turns tick by tick. The
compiled executor is also timed back to back ("alone"), as RTAMT is: interleaved with the other
rows, each of its ticks starts with colder caches, which at N = 1 doubles it.

    python bench/engine.py [--ticks 300] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).parent))
from hri_floor import HriFloor  # noqa: E402

from cep_supervisor import Supervisor, load_model  # noqa: E402
from cep_supervisor.adapters.sim.scripted import SCENARIOS, hri_episode  # noqa: E402

FIELDS = ("tcp", "tcp_prev", "force", "keypoints", "target", "hri_mode", "progress", "t_ep")


def episodes() -> list[dict[str, np.ndarray]]:
    """Each scripted scenario as arrays over its ticks (several noisy variants)."""
    out = []
    for seed in range(3):
        for name in SCENARIOS:
            msgs = hri_episode(name, seed=seed, noise=0.02, wait=15 + 5 * seed)
            out.append({k: np.array([m["fields"][k] for m in msgs], dtype=float) for k in FIELDS})
    return out


class Workload:
    """N environments, each cycling through one scripted episode from its own offset."""

    def __init__(self, n: int, eps: list[dict]):
        rng = np.random.default_rng(n)
        self.n = n
        self.eps = eps
        self.which = rng.integers(len(eps), size=n)
        self.offset = rng.integers(0, 200, size=n)
        self.lengths = np.array([len(eps[i]["tcp"]) for i in self.which])

    def tick(self, k: int):
        pos = self.offset + k
        step = pos % self.lengths
        episode = pos // self.lengths
        fields = {}
        for name in FIELDS:
            shape = self.eps[0][name].shape[1:]
            arr = np.empty((self.n,) + shape)
            for e in np.unique(self.which):
                rows = np.flatnonzero(self.which == e)
                arr[rows] = self.eps[e][name][step[rows]]
            fields[name] = arr
        return fields, step.astype(float), episode


def rtamt_monitors(n: int):
    import rtamt

    monitors = []
    for _ in range(n):
        spec = rtamt.StlDiscreteTimeSpecification()
        for var in ("y", "yp", "vel", "d", "hx", "hy", "mode", "disp", "ted", "out"):
            spec.declare_var(var, "float")
        # the property constraints of the HRI situations and conditions, as one STL formula
        spec.spec = (
            "out = ((vel == 0.0) or (y < yp) or (y > yp)) and (d > 0.15) and "
            "((hx < 0.0) or ((mode == 0.0) and (hy > 0.0)) or ((mode == 0.0) and "
            "(hy < 0.0)) or ((mode == 1.0) and (hy > 0.0)) or ((mode == 1.0) and "
            "(hy < 0.0))) and (disp < 0.1) and (disp > -0.1) and (ted <= 0.02)"
        )
        spec.parse()
        monitors.append(spec)
    return monitors


def rtamt_inputs(fields, step):
    """The scalar signals RTAMT monitors need, per environment (computed outside the timing)."""
    tcp, prev, kp = fields["tcp"], fields["tcp_prev"], fields["keypoints"]
    d = np.linalg.norm(kp - tcp[:, None, :], axis=-1)
    d = np.where(np.isnan(d), np.inf, d)
    i = d.argmin(1)
    near = kp[np.arange(len(i)), i]
    vel = np.linalg.norm(tcp - prev, axis=1) / 0.01
    ted = np.linalg.norm(fields["target"] - tcp[:, :2], axis=1)
    cols = (
        tcp[:, 1],
        prev[:, 1],
        vel,
        d.min(1),
        near[:, 0],
        near[:, 1],
        fields["hri_mode"],
        tcp[:, 1] - 0.0,
        ted,
    )
    names = ("y", "yp", "vel", "d", "hx", "hy", "mode", "disp", "ted")
    return [
        [(nm, float(c[j])) for nm, c in zip(names, cols, strict=True)] for j in range(len(step))
    ]


def model_without_approach():
    """The HRI model less its two trajectory (Approach) conditions."""
    from cep_supervisor import compile_model
    from cep_supervisor.lang import resolve_model_path

    text = resolve_model_path("hri_disassembly").read_text()
    kept = [
        block
        for block in text.split("\n  [[solutions.conditions]]\n")
        if not block.lstrip().startswith('name = "Approach"')
    ]
    return compile_model("\n  [[solutions.conditions]]\n".join(kept))


BACKENDS = ("numpy", "compiled")


def measure(n: int, ticks: int, repeats: int, eps, with_rtamt: bool, model=None) -> dict:
    """Median tick times (s) of each executor and the floor, whether they agree, the state's
    bytes per environment, and RTAMT's tick."""
    full = model is None
    model = model or load_model("hri_disassembly")
    work = Workload(n, eps)
    inputs = [work.tick(k) for k in range(ticks)]
    names = (*BACKENDS, "floor")
    medians = {k: [] for k in names}
    agree = dict.fromkeys(BACKENDS, True)
    state = {}
    for _ in range(repeats):
        times = {k: [] for k in names}
        sups = {b: Supervisor(model, n_envs=n, backend=b) for b in BACKENDS}
        floor = HriFloor(n) if full else None
        for fields, step, episode in inputs:
            answers = {}
            for b, sup in sups.items():
                t0 = time.perf_counter()
                answers[b] = sup.step(fields, step=step, episode=episode)
                times[b].append(time.perf_counter() - t0)
            if floor is not None:
                t0 = time.perf_counter()
                reward, has, term, hint = floor.step(fields, step, episode)
                times["floor"].append(time.perf_counter() - t0)
                for b, fb in answers.items():
                    agree[b] &= bool(
                        np.array_equal(fb.reward, reward)
                        and np.array_equal(fb.has_reward, has)
                        and np.array_equal(fb.terminate, term)
                        and np.array_equal(fb.hint, hint)
                    )
        for k, v in times.items():
            if v:
                medians[k].append(float(np.median(v)))
        state = {b: sup.state_bytes() / n for b, sup in sups.items()}
    # the best of the repeats' medians: the machine's noise only ever adds time
    out = {k: min(v) for k, v in medians.items() if v}
    out["agree"] = agree if full else None
    out["state_bytes_per_env"] = state
    # the compiled executor back to back, as RTAMT is timed: no other row's work between its
    # ticks to evict its caches (interleaved, each tick starts colder)
    alone = []
    for _ in range(repeats):
        sup = Supervisor(model, n_envs=n, backend="compiled")
        ts = []
        for fields, step, episode in inputs:
            t0 = time.perf_counter()
            sup.step(fields, step=step, episode=episode)
            ts.append(time.perf_counter() - t0)
        alone.append(float(np.median(ts)))
    out["compiled_alone"] = min(alone)
    if with_rtamt:
        monitors = rtamt_monitors(n)
        signals = [rtamt_inputs(f, s) for f, s, _ in inputs[: min(ticks, 100)]]
        rt = []
        for k, per_env in enumerate(signals):
            t0 = time.perf_counter()
            for mon, sig in zip(monitors, per_env, strict=True):
                mon.update(k, sig)
            rt.append(time.perf_counter() - t0)
        out["rtamt"] = float(np.median(rt))
    return out


def rate(n: int, seconds: float | None) -> float | None:
    return None if seconds is None else n / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 4096])
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    eps = episodes()
    lean = model_without_approach()
    rows = []
    for n in args.sizes:
        ticks = args.ticks if n < 4096 else max(60, args.ticks // 3)
        r = measure(n, ticks, args.repeats, eps, with_rtamt=n <= 64)
        r2 = measure(n, ticks, args.repeats, eps, with_rtamt=False, model=lean)
        rows.append(
            {
                "n": n,
                "engine_numpy": rate(n, r["numpy"]),
                "engine_compiled": rate(n, r["compiled"]),
                "floor": rate(n, r["floor"]),
                "rtamt": rate(n, r.get("rtamt")),
                "tick_us_numpy": r["numpy"] * 1e6,
                "tick_us_compiled": r["compiled"] * 1e6,
                "engine_compiled_alone": rate(n, r["compiled_alone"]),
                "tick_us_compiled_alone": r["compiled_alone"] * 1e6,
                "tick_us_floor": r["floor"] * 1e6,
                "tick_us_rtamt": None if "rtamt" not in r else r["rtamt"] * 1e6,
                "agree_with_floor": r["agree"],
                "state_bytes_per_env": r["state_bytes_per_env"],
                "without_approach": {
                    "engine_numpy": rate(n, r2["numpy"]),
                    "engine_compiled": rate(n, r2["compiled"]),
                },
            }
        )
    if args.json:
        print(json.dumps({"rows": rows}, indent=1))
        return
    table = Table(title="HRI model, env-ticks/s (median tick; higher is better)")
    for col in ("N", "compiled", "tick (us)", "alone", "tick (us)  ", "numpy", "tick (us) ",
                "floor (numpy)", "compiled/floor", "rtamt", "alone/rtamt", "agree",
                "state B/env"):  # fmt: skip
        table.add_column(col, justify="right")
    for row in rows:
        n, rt = row["n"], row["rtamt"]
        table.add_row(
            str(n),
            f"{row['engine_compiled']:,.0f}",
            f"{row['tick_us_compiled']:,.1f}",
            f"{row['engine_compiled_alone']:,.0f}",
            f"{row['tick_us_compiled_alone']:,.1f}",
            f"{row['engine_numpy']:,.0f}",
            f"{row['tick_us_numpy']:,.1f}",
            f"{row['floor']:,.0f}",
            f"{row['engine_compiled'] / row['floor']:.2f}x",
            "-" if rt is None else f"{rt:,.0f}",
            "-" if rt is None else f"{row['engine_compiled_alone'] / rt:.1f}x",
            "yes" if all(row["agree_with_floor"].values()) else "NO",
            f"{row['state_bytes_per_env']['numpy']:,.0f}",
        )
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    lean_table = Table(title="the same without the two Approach (trajectory) conditions")
    for col in ("N", "compiled env-ticks/s", "numpy env-ticks/s"):
        lean_table.add_column(col, justify="right")
    for row in rows:
        w = row["without_approach"]
        lean_table.add_row(
            str(row["n"]), f"{w['engine_compiled']:,.0f}", f"{w['engine_numpy']:,.0f}"
        )
    console.print(lean_table)


if __name__ == "__main__":
    main()
