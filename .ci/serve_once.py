"""CI: `cep-supervisor serve` answers a lock-step state over loopback Zenoh, then stops on
SIGTERM with exit status 0. Usage: python serve_once.py PATH/TO/cep-supervisor"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys

from cep_supervisor.service.client import SupervisorClient


def main(command: str) -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    daemon = subprocess.Popen(
        [command, "serve", "--model", "hri_disassembly", "--listen", endpoint]
    )
    try:
        with SupervisorClient(connect=[endpoint]) as client:
            client.wait_for_supervisor(timeout=30)
            state = {
                "v": 1, "env": 0, "episode": 0, "step": 0, "seq": 0, "t": 0.0,
                "fields": {"tcp": [0.65, 0.0, 0.1], "tcp_prev": [0.65, 0.0, 0.1],
                           "force": [0.0, 0.0, 0.0], "keypoints": [[-0.45, 0.0, 1.0]] * 17,
                           "target": [0.55, 0.25], "hri_mode": 0.0, "progress": 0.0,
                           "t_ep": 0.0},
            }  # fmt: skip
            feedback = client.evaluate(state, timeout=10)
            assert feedback["seq"] == 0 and "reward" in feedback, feedback
    finally:
        daemon.send_signal(signal.SIGTERM)
        code = daemon.wait(timeout=30)
    return code


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
