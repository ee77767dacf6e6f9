"""A small client for agent processes: publish states, await feedback, or evaluate lock-step.

    with SupervisorClient(connect=["tcp/127.0.0.1:7447"]) as sup:
        sup.wait_for_supervisor(timeout=5.0)
        fb = sup.evaluate(state)                 # one state in, its feedback back
        fbs = sup.evaluate_many(states)          # several environments, queried together
        sup.publish(state); fb = sup.feedback(env, seq)   # or streaming
        fb = sup.evaluate_batch("g", batch)      # a batch in, the batch's feedback back

A supervisor that does not answer in time raises `SupervisorTimeout`; a rejected state raises
`SupervisorError` with the daemon's error code. Nothing ever blocks without a timeout.
"""

from __future__ import annotations

import queue
import threading
import time

import zenoh

from . import protocol as P
from .transport import ZenohOptions, make_config


class SupervisorTimeout(TimeoutError):
    pass


class SupervisorError(RuntimeError):
    def __init__(self, message: dict):
        super().__init__(f"{message.get('code')}: {message.get('detail')}")
        self.code = message.get("code")
        self.detail = message.get("detail")
        self.seq = message.get("seq")


def _reply_error(payload: bytes, state: dict) -> Exception:
    """The exception for an error reply: the daemon's (a msgpack error message), or one
    Zenoh itself sent (plain text, e.g. while a supervisor restarts)."""
    try:
        message = P.unpack(payload)
    except P.ProtocolError:
        text = payload.decode("utf-8", "replace")
        if "timeout" in text.lower():
            return SupervisorTimeout(
                f"no feedback for env {state.get('env')} seq {state.get('seq')}: {text}"
            )
        return SupervisorError({"code": "transport", "detail": text, "seq": state.get("seq")})
    if not isinstance(message, dict):
        message = {"code": "transport", "detail": repr(message)}
    return SupervisorError(message)


class SupervisorClient:
    def __init__(
        self,
        *,
        connect: list[str] | None = None,
        options: ZenohOptions | None = None,
        prefix: str = "cep",
        session: zenoh.Session | None = None,
    ):
        self.prefix = prefix
        if session is None:
            options = options or ZenohOptions(connect=list(connect or []))
            session = zenoh.open(make_config(options, default_listen=False))
            self._owns = True
        else:
            self._owns = False
        self.z = session
        self._inbox: dict[str, queue.Queue] = {}
        self._subs: dict[str, object] = {}
        self._lock = threading.Lock()

    def __enter__(self) -> SupervisorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for sub in self._subs.values():
            sub.undeclare()
        self._subs.clear()
        if self._owns:
            self.z.close()

    # ------------------------------------------------------------------------------ discovery
    def supervisors(self, timeout: float = 1.0) -> list[str]:
        """The ids of the supervisors whose liveliness tokens are visible."""
        ids = []
        for reply in self.z.liveliness().get(f"{self.prefix}/@supervisor/*", timeout=timeout):
            if reply.ok is not None:
                ids.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return ids

    def wait_for_supervisor(self, timeout: float = 10.0) -> list[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = self.supervisors(timeout=min(1.0, max(0.1, deadline - time.monotonic())))
            if found:
                return found
            time.sleep(0.05)
        raise SupervisorTimeout(f"no supervisor under {self.prefix}/@supervisor after {timeout} s")

    def status(self, timeout: float = 1.0) -> list[dict]:
        out = []
        replies = self.z.get(
            f"{self.prefix}/@supervisor/*/status",
            timeout=timeout,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        for reply in replies:
            if reply.ok is not None:
                out.append(P.unpack(reply.ok.payload.to_bytes()))
        return out

    # ------------------------------------------------------------------------------ lock-step
    def evaluate(self, state: dict, timeout: float = 1.0) -> dict:
        """Send one state to `<prefix>/<env>/evaluate` and return its feedback."""
        key = f"{self.prefix}/{state['env']}/evaluate"
        replies = self.z.get(key, payload=P.pack(state), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return P.unpack(reply.ok.payload.to_bytes())
            raise _reply_error(reply.err.payload.to_bytes(), state)
        raise SupervisorTimeout(
            f"no feedback for env {state['env']} seq {state.get('seq')} "
            f"within {timeout} s (is a supervisor running?)"
        )

    def evaluate_many(self, states: list[dict], timeout: float = 1.0) -> list[dict]:
        """`evaluate` for several states (of different environments) at once: all queries
        are sent before any reply is awaited. Replies come back in the order of `states`."""
        pending = [
            (
                s,
                self.z.get(
                    f"{self.prefix}/{s['env']}/evaluate", payload=P.pack(s), timeout=timeout
                ),
            )
            for s in states
        ]
        out = []
        for state, replies in pending:
            for reply in replies:
                if reply.ok is not None:
                    out.append(P.unpack(reply.ok.payload.to_bytes()))
                    break
                raise _reply_error(reply.err.payload.to_bytes(), state)
            else:
                raise SupervisorTimeout(
                    f"no feedback for env {state['env']} seq {state.get('seq')} "
                    f"within {timeout} s (is a supervisor running?)"
                )
        return out

    # ------------------------------------------------------------------------------ streaming
    def _watch(self, env) -> queue.Queue:
        key = str(env)
        with self._lock:
            box = self._inbox.get(key)
            if box is None:
                box = self._inbox[key] = queue.Queue()
                for kind in ("feedback", "errors"):
                    self._subs[f"{key}/{kind}"] = self.z.declare_subscriber(
                        f"{self.prefix}/{key}/{kind}",
                        lambda s, kind=kind: box.put((kind, P.unpack(s.payload.to_bytes()))),
                    )
        return box

    def watch(self, env) -> None:
        """Subscribe to an environment's feedback and errors before publishing to it."""
        self._watch(env)

    def publish(self, state: dict) -> None:
        self._watch(state["env"])
        self.put(f"{self.prefix}/{state['env']}/state", P.pack(state))

    def publish_batch(self, group: str, batch: dict) -> None:
        self._watch(f"batch/{group}")
        self.put(f"{self.prefix}/batch/{group}/state", P.pack(batch))

    def evaluate_batch(self, group: str, batch: dict, timeout: float = 1.0) -> dict:
        """Publish a batch and return its feedback (the message whose `seq` column equals the
        batch's). A row the supervisor rejects raises `SupervisorError`."""
        self.publish_batch(group, batch)
        want = P.decode_native(batch["seq"]).tolist()
        box = self._watch(f"batch/{group}")
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SupervisorTimeout(
                    f"no feedback for batch group {group!r} within {timeout} s "
                    "(is a supervisor running?)"
                )
            try:
                kind, msg = box.get(timeout=left)
            except queue.Empty:
                continue
            if kind == "errors":
                if msg.get("code") == P.SEQ_GAP or msg.get("seq") not in want:
                    continue
                raise SupervisorError(msg)
            if P.decode_native(msg["seq"]).tolist() == want:
                return msg

    def put(self, key: str, payload: bytes) -> None:
        """Publish raw bytes, blocking rather than dropping when Zenoh's queues are full."""
        self.z.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def feedback(self, env, seq: int | None = None, timeout: float = 1.0) -> dict:
        """The next feedback of `env` (the one answering `seq` if given); errors raise."""
        box = self._watch(env)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SupervisorTimeout(f"no feedback for env {env} seq {seq} within {timeout} s")
            try:
                kind, msg = box.get(timeout=left)
            except queue.Empty:
                continue
            if seq is not None and msg.get("seq") is not None and msg["seq"] < seq:
                continue  # an answer to an earlier state
            if kind == "errors":
                if msg.get("code") == P.SEQ_GAP:
                    continue
                raise SupervisorError(msg)
            return msg
