"""Zenoh configuration shared by the daemon, the client and the adapters.

The default is what runs with nothing else installed: a peer listening on loopback only, with
multicast and gossip scouting off. A Zenoh JSON5 file, endpoints and `KEY:VALUE` overrides
(as zenoh-python's examples take them) change it; `--connect` to routers is how it runs across
machines.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import zenoh

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass
class ZenohOptions:
    config_file: str | None = None
    mode: str | None = None  # peer (default), client, router
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)  # "path/to/key:json5 value"

    @classmethod
    def add_arguments(cls, parser) -> None:
        g = parser.add_argument_group("zenoh")
        g.add_argument("--zenoh-config", dest="zenoh_config", help="a Zenoh JSON5 config file")
        g.add_argument(
            "--mode",
            choices=["peer", "client", "router"],
            help="Zenoh session mode (default: peer)",
        )
        g.add_argument(
            "--listen",
            action="append",
            default=[],
            help=f"endpoint to listen on (repeatable); default {DEFAULT_LISTEN}, unless "
            "--connect or a config file is given",
        )
        g.add_argument(
            "--connect",
            action="append",
            default=[],
            help="endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7447",
        )
        g.add_argument(
            "--cfg",
            action="append",
            default=[],
            metavar="KEY:VALUE",
            help="a config override, e.g. 'transport/link/tx/lease:5000'",
        )

    @classmethod
    def from_args(cls, args) -> ZenohOptions:
        return cls(args.zenoh_config, args.mode, args.listen, args.connect, args.cfg)


def make_config(opts: ZenohOptions | None = None, *, default_listen: bool = True) -> zenoh.Config:
    opts = opts or ZenohOptions()
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    if not opts.config_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
    if opts.mode:
        conf.insert_json5("mode", json.dumps(opts.mode))
    listen = opts.listen or (
        [DEFAULT_LISTEN] if default_listen and not opts.config_file and not opts.connect else []
    )
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(opts.connect))
    for item in opts.overrides:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    return conf
