"""The key-expression layout of the wire protocol (docs/protocol.md), under one prefix: what
the daemon declares, the client and the adapters publish and query, the access control of a
secure deployment allows, and a recording's channels are named by.

    <prefix>/<env>/{state, evaluate, feedback, events, errors}
    <prefix>/batch/<group>/{state, feedback, events, errors}
    <prefix>/@supervisor/<id>            (liveliness token)
    <prefix>/@supervisor/<id>/status     (queryable)
"""

from __future__ import annotations

from dataclasses import dataclass

BATCH = "batch"
STATE_KINDS = ("state", "evaluate")  # the topics that carry states (evaluate: its queries)
ANSWER_KINDS = ("feedback", "events", "errors")


@dataclass(frozen=True)
class Keys:
    prefix: str = "cep"

    def env(self, env, kind: str) -> str:
        """`<prefix>/<env>/<kind>`; `env` may be a key-expression chunk such as `*`, or what
        `where` returns (`batch/<group>` too)."""
        return f"{self.prefix}/{env}/{kind}"

    def batch(self, group, kind: str) -> str:
        return f"{self.prefix}/{BATCH}/{group}/{kind}"

    def supervisor(self, sid: str = "*") -> str:
        return f"{self.prefix}/@supervisor/{sid}"

    def status(self, sid: str = "*") -> str:
        return f"{self.prefix}/@supervisor/{sid}/status"

    def where(self, key: str) -> str:
        """What a key names below the prefix, without its kind: `<env>` or `batch/<group>`
        (where its errors go)."""
        return key[len(self.prefix) + 1 :].rpartition("/")[0]

    def group(self, key: str) -> str | None:
        """The batch group of a `<prefix>/batch/<group>/<kind>` key, else None."""
        where = self.where(key)
        return where[len(BATCH) + 1 :] if where.startswith(BATCH + "/") else None


def kind_of(key: str) -> str:
    """The kind of a key (its last chunk): state, feedback, events, ..."""
    return key.rpartition("/")[2]
