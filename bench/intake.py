"""The intake's cost per streamed state, in one process (no Zenoh, no engine), beside
msgpack-python's decoding of the same bytes in the same run.

- `decode_states` on runs of 64 plain states (the scripted episodes, fields in the binary
  array form, as the simulation sends them): msgspec's typed decoding with its checks, the
  fields joined into batch columns;
- msgpack-python's `unpackb` of the same payloads, nothing checked and no columns made: what
  the intake's decoding took before msgspec (a floor of that intake: its checks and columns
  came on top);
- `decode_states` on the same states with their fields as lists (read in place like the
  binary form where they are rectangular lists of float64s; the full check otherwise).

The target: the intake at most half of msgpack-python's decoding alone.

    python bench/intake.py [--runs 400] [--json]
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).parent))
from daemon import Restamped  # noqa: E402

from cep_supervisor.service import protocol as P  # noqa: E402
from cep_supervisor.service.intake import decode_states  # noqa: E402


def runs(envs: int, count: int) -> tuple[list, list]:
    """`count` runs of `envs` environments' states: (plain payloads, the same as lists)."""
    streams = [Restamped(f"s{e}", e) for e in range(envs)]
    plain = [[(f"s{e}", s.next_payload()) for e, s in enumerate(streams)] for _ in range(count)]
    lists = []
    for run in plain:
        msgs = [(k, P.unpack(b)) for k, b in run]
        for _, m in msgs:
            m["fields"] = {k: P.decode_native(v).tolist() for k, v in m["fields"].items()}
        lists.append([(k, P.pack(m)) for k, m in msgs])
    return plain, lists


def per_state(fn, batches: list, envs: int) -> float:
    """The median of `fn` over the runs (the first fifth left out), in us per state."""
    took = []
    for batch in batches:
        t = time.perf_counter()
        fn(batch)
        took.append(time.perf_counter() - t)
    return float(np.median(took[len(took) // 5 :])) / envs * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=400, help="runs of 64 states")
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    args = parser.parse_args()
    envs = 64
    plain, lists = runs(envs, args.runs)
    gc.collect()
    gc.freeze()  # as `serve` does

    def unpack(batch):
        return [msgpack.unpackb(b, raw=False, strict_map_key=False) for _, b in batch]

    rows = {"msgpack": [], "intake": [], "full": []}
    for _ in range(3):  # interleaved, so that each sees the machine's moods
        rows["msgpack"].append(per_state(unpack, plain, envs))
        rows["intake"].append(per_state(decode_states, plain, envs))
        rows["full"].append(per_state(decode_states, lists, envs))
    result = {k: float(np.median(v)) for k, v in rows.items()}
    result["intake / msgpack"] = result["intake"] / result["msgpack"]
    if args.json:
        print(json.dumps(result, indent=1))
        return
    table = Table(title=f"the intake, runs of {envs} states (us per state, medians)")
    for col in ("", "us per state", "/ msgpack-python's unpackb"):
        table.add_column(col, justify="right")
    names = {
        "msgpack": "msgpack-python unpackb alone (nothing checked, no columns)",
        "intake": "decode_states, plain form (msgspec: decoded, checked, columns)",
        "full": "decode_states, fields as lists (read in place)",
    }
    for key, name in names.items():
        table.add_row(name, f"{result[key]:.2f}", f"{result[key] / result['msgpack']:.2f}x")
    Console(width=max(Console().width, 110)).print(table)


if __name__ == "__main__":
    main()
