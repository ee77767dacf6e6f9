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
from dataclasses import dataclass
from pathlib import Path

import zenoh

from .options import add_options, from_args, option

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
SAFE = {  # key -> its value where nothing sets it
    "scouting/multicast/enabled": "false",
    "scouting/gossip/enabled": "false",
}
# What the sessions that send the supervisor's answers (the daemon's, the deployment's
# router) set where nothing else does: how long an answer waits for a subscriber's full link
# before it is dropped for that subscriber (µs; Zenoh's own default is 1 ms). A reader that
# pauses this long loses nothing; while the link stays full, later answers to it are dropped
# at once (docs/protocol.md, "Slow subscribers").
ANSWER_DEFAULTS = {"transport/link/tx/queue/congestion_control/drop/wait_before_drop": 50_000}


def set_paths(doc: dict, settings: dict) -> dict:
    """Set `{"a/b": 1}`-style settings in a config document (`doc["a"]["b"] = 1`), as
    `insert_json5` does in a `zenoh.Config`."""
    for key, value in settings.items():
        *parents, last = key.split("/")
        node = doc
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return doc


@dataclass
class ZenohOptions:
    """How a session connects (the command line's "zenoh" options: declared here)."""

    config_file: str | None = option(
        None, "a Zenoh JSON5 config file; what it leaves unset keeps the defaults here "
        "(scouting off, the listen endpoints below)", flags=("--zenoh-config",),
        dest="zenoh_config",
    )  # fmt: skip
    mode: str | None = option(
        None, "Zenoh session mode (default: peer)", choices=["peer", "client", "router"]
    )
    listen: list[str] = option(
        default_factory=list, action="append",
        help=f"endpoint to listen on (repeatable); default {DEFAULT_LISTEN}, or none where the "
        "session connects out (--connect, or a config file's endpoints), never every interface",
    )  # fmt: skip
    connect: list[str] = option(
        default_factory=list, action="append",
        help="endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7447",
    )  # fmt: skip
    overrides: list[str] = option(  # "path/to/key:json5 value"
        default_factory=list, action="append", flags=("--cfg",), dest="cfg",
        metavar="KEY:VALUE", help="a config override, e.g. 'transport/link/tx/lease:5000'",
    )  # fmt: skip

    @classmethod
    def add_arguments(cls, parser) -> None:
        add_options(parser, cls, title="zenoh")

    @classmethod
    def from_args(cls, args) -> ZenohOptions:
        return from_args(cls, args)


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


def make_config(
    opts: ZenohOptions | None = None, *, default_listen: bool = True, defaults: dict | None = None
) -> zenoh.Config:
    """The session's config. `default_listen`: a session that connects to nothing listens on
    DEFAULT_LISTEN unless told otherwise (the daemon); without it, it listens nowhere (an
    agent). `defaults`: more settings (key -> JSON5 value) where nothing sets them."""
    opts = opts or ZenohOptions()
    doc = config_keys(opts.config_file) if opts.config_file else {}
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    for key, value in {**SAFE, **(defaults or {})}.items():
        if not _sets(doc, key):
            conf.insert_json5(key, value if isinstance(value, str) else json.dumps(value))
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
