"""A Zenoh router on loopback in a process of its own (tests/test_fairness.py), as the secure
deployment's (`deploy`) but without its TLS: the daemon and the agents connect to it as
clients, and it forwards each answer as the daemon's config has it forwarded
(`transport.ANSWER_DEFAULTS`).

    python zenoh_router.py ENDPOINT [OVERRIDE ...]

listens on ENDPOINT with Zenoh config OVERRIDEs (`path:value`), prints `ready`, and runs until
its input closes."""

import sys

import zenoh

from cep_supervisor.service.transport import ANSWER_DEFAULTS, ZenohOptions, make_config


def main() -> None:
    opts = ZenohOptions(mode="router", listen=[sys.argv[1]], overrides=sys.argv[2:])
    z = zenoh.open(make_config(opts, defaults=ANSWER_DEFAULTS))
    print("ready", flush=True)
    sys.stdin.read()
    z.close()


if __name__ == "__main__":
    main()
