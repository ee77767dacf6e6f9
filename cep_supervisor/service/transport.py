"""Zenoh configuration shared by the daemon, the client and the adapters.

The default is what runs with nothing else installed: a peer listening on loopback only, with
multicast and gossip scouting off. A Zenoh JSON5 file, endpoints and `KEY:VALUE` overrides
(as zenoh-python's examples take them) change it; `--connect` to routers is how it runs across
machines. Whatever they leave unset keeps the safe default: scouting off, and listening on
loopback only (nowhere for a session that connects out, or a client's), never Zenoh's own
default of every interface.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
SAFE = {  # key -> its value where nothing sets it
    "scouting/multicast/enabled": "false",
    "scouting/gossip/enabled": "false",
}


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
        g.add_argument(
            "--zenoh-config",
            dest="zenoh_config",
            help="a Zenoh JSON5 config file; what it leaves unset keeps the defaults here "
            "(scouting off, the listen endpoints below)",
        )
        g.add_argument(
            "--mode",
            choices=["peer", "client", "router"],
            help="Zenoh session mode (default: peer)",
        )
        g.add_argument(
            "--listen",
            action="append",
            default=[],
            help=f"endpoint to listen on (repeatable); default {DEFAULT_LISTEN}, or none "
            "where the session connects out (--connect, or a config file's endpoints), never "
            "every interface",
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


def config_keys(path: str) -> dict:
    """What a Zenoh config file sets (JSON5 or JSON; YAML with PyYAML), to tell the keys it
    sets from those it leaves to the defaults."""
    text = Path(path).read_text(encoding="utf-8")
    if Path(path).suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(
                f"{path}: reading a YAML Zenoh config needs PyYAML (pip install pyyaml); or "
                "write it as JSON5"
            ) from None
        doc = yaml.safe_load(text)
    else:
        import json5

        try:
            doc = json5.loads(text)
        except ValueError as exc:
            raise ValueError(f"{path}: not a JSON5 Zenoh config: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a Zenoh config is a map of settings")
    return doc


def _sets(doc: dict, key: str) -> bool:
    for part in key.split("/"):
        if not isinstance(doc, dict) or part not in doc:
            return False
        doc = doc[part]
    return True


def make_config(opts: ZenohOptions | None = None, *, default_listen: bool = True) -> zenoh.Config:
    """The session's config. `default_listen`: a session that connects to nothing listens on
    DEFAULT_LISTEN unless told otherwise (the daemon); without it, it listens nowhere (an
    agent)."""
    opts = opts or ZenohOptions()
    doc = config_keys(opts.config_file) if opts.config_file else {}
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    for key, value in SAFE.items():
        if not _sets(doc, key):
            conf.insert_json5(key, value)
    if opts.mode:
        conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(opts.connect))
    file_connects = _sets(doc, "connect/endpoints") and bool(doc["connect"]["endpoints"])
    connects = bool(opts.connect) or file_connects
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(opts.listen))
    elif not _sets(doc, "listen/endpoints"):  # never Zenoh's default: every interface
        listen = [DEFAULT_LISTEN] if default_listen and not connects else []
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    for item in opts.overrides:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--cfg takes KEY:VALUE, got {item!r}")
        conf.insert_json5(key, value)
    return conf
