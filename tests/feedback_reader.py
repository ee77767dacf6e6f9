"""A feedback subscriber in a process of its own (tests/test_fairness.py), as another program
on the machine would be: a test's own process runs pytest, the flood's sender and a lock-step
client, and a reader that shares it can pause for reasons of the test's own (the interpreter's
lock, a collection over everything the session imported), which is not what is tested.

    python feedback_reader.py PORT MODE KEY [--stuck]

subscribes to KEY (MODE: peer or client) and prints `ready`; with --stuck, its callback takes
the first sample and then waits until told to read again, so its link fills and stays full.
Commands on stdin, one a line: `count` prints how many samples came, by key, as JSON; `ask
ENV` sends a lock-step query for environment ENV with Zenoh's BLOCK congestion control (the
reply then waits for this reader's link, full as it may be) and prints `asked`; `go` lets a
stuck reader read again; end of input closes it."""

import json
import sys
import threading
from collections import Counter

import zenoh

from cep_supervisor.adapters.sim.scripted import hri_episode
from cep_supervisor.service import protocol as P
from cep_supervisor.service.transport import ZenohOptions, make_config


def main() -> None:
    port, mode, key = sys.argv[1], sys.argv[2], sys.argv[3]
    stuck = "--stuck" in sys.argv[4:]
    got: Counter = Counter()
    go = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got[str(sample.key_expr)] += 1
        if stuck:
            go.wait()

    opts = ZenohOptions(mode=None if mode == "peer" else mode,
                        connect=[f"tcp/127.0.0.1:{port}"])  # fmt: skip
    z = zenoh.open(make_config(opts, default_listen=False))
    z.declare_subscriber(key, on_sample)
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() == "count":
            with lock:
                print(json.dumps(got), flush=True)
        elif line.startswith("ask "):
            env = int(line.split()[1])
            state = hri_episode("cooperative-right", env=env)[0]
            z.get(f"cep/{env}/evaluate", payload=P.pack(state), timeout=60,
                  congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
            print("asked", flush=True)
        elif line.strip() == "go":
            go.set()
    go.set()
    z.close()


if __name__ == "__main__":
    main()
