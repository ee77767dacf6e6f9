"""A small client for agent processes: publish states, await feedback, or evaluate lock-step.

    with SupervisorClient(connect=["tcp/127.0.0.1:7447"]) as sup:
        sup.wait_for_supervisor(timeout=5.0)
        fb = sup.evaluate(state)                 # one state in, its feedback back
        fbs = sup.evaluate_many(states)          # several environments, queried together
        sup.publish(state); fb = sup.feedback(env, seq)   # or streaming
        fb = sup.evaluate_batch("g", batch)      # a batch in, the batch's feedback back

A supervisor that does not answer in time raises `SupervisorTimeout` (`SupervisorUnavailable`,
a kind of it, where no supervisor took the query at all: the call still waits out its timeout,
so that a retry loop does not spin); a rejected state raises `SupervisorError` with the
daemon's error code. Nothing ever blocks without a timeout.

The answers it takes are the ones it asked for: `feedback(env, seq)` the feedback (or error)
of exactly that `seq`, `evaluate` a reply from a supervisor it knows (its Zenoh id, learnt from
the supervisors' status replies, or only those of the ids given as `supervisor_ids`). On an
open network that keeps stray sessions' answers out, not an attacker's: only the secure
deployment (TLS and access control, docs/deployment.md) does that.
"""

from __future__ import annotations

import queue
import threading
import time

import zenoh

from . import protocol as P
from .keys import Keys
from .transport import ZenohOptions, make_config

LATER = 4096  # answers kept for a later call: those of the next LATER seqs after the one asked


class SupervisorTimeout(TimeoutError):
    pass


class SupervisorUnavailable(SupervisorTimeout):
    """No supervisor took the query: none runs, none serves that environment, or access
    control denied it. Raised once the call's timeout has passed."""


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


def _env_of(state) -> str:
    """The key-expression chunk of a state's environment (docs/protocol.md, "Key
    expressions"); a ValueError that names what is wrong before anything is sent."""
    if not isinstance(state, dict):
        raise ValueError(f"a state is a dict (docs/protocol.md#state), got {type(state).__name__}")
    if "env" not in state:
        raise ValueError(
            "the state has no 'env' key: every state names its environment (an integer or a "
            f"string), got the keys {sorted(map(str, state))}"
        )
    env = state["env"]
    if isinstance(env, bool) or not isinstance(env, (int, str)):
        raise ValueError(f"the state's 'env' must be an integer or a string, got {env!r}")
    text = str(env)
    if not text or any(c in text for c in "/*$?#"):
        raise ValueError(
            f"the state's 'env' {text!r} must be one key-expression chunk: not empty, no '/', "
            "'*', '$', '?' or '#'"
        )
    return text


def _unpacked(sample) -> object:
    """A sample's payload decoded; None where it is not msgpack (it is no answer)."""
    try:
        return P.unpack(sample.payload.to_bytes())
    except P.ProtocolError:
        return None


class SupervisorClient:
    def __init__(
        self,
        *,
        connect: list[str] | None = None,
        options: ZenohOptions | None = None,
        prefix: str = "cep",
        session: zenoh.Session | None = None,
        supervisor_ids: list[str] | None = None,
    ):
        """supervisor_ids: the ids (`serve --id`) of the supervisors whose lock-step replies
        are taken (default: any whose status answers)."""
        self.prefix = prefix
        self.keys = Keys(prefix)
        self.supervisor_ids = None if supervisor_ids is None else set(supervisor_ids)
        self._known: set[str] = set()  # Zenoh ids of the supervisors whose replies count
        if session is None:
            options = options or ZenohOptions(connect=list(connect or []))
            session = zenoh.open(make_config(options, default_listen=False))
            self._owns = True
        else:
            self._owns = False
        self.z = session
        self._inbox: dict[str, queue.Queue] = {}
        self._later: dict[str, dict[int, tuple[str, dict]]] = {}  # answers to later seqs
        # per environment: the episode of each seq it sent (the last LATER of them), and the
        # episode of its last state: answers are matched to the episode of their seq
        self._sent: dict[str, dict[int, object]] = {}
        self._episode: dict[str, object] = {}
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
        for reply in self.z.liveliness().get(self.keys.supervisor(), timeout=timeout):
            if reply.ok is not None:
                ids.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return ids

    def wait_for_supervisor(self, timeout: float = 10.0) -> list[str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = self.supervisors(timeout=min(1.0, max(0.1, deadline - time.monotonic())))
            if found:
                self.status(timeout=min(1.0, max(0.1, deadline - time.monotonic())))
                return found
            time.sleep(0.05)
        raise SupervisorTimeout(f"no supervisor under {self.prefix}/@supervisor after {timeout} s")

    def status(self, timeout: float = 1.0) -> list[dict]:
        """Every supervisor's status (the ones of `supervisor_ids`, if given); the Zenoh ids
        of those that answer become the known supervisors."""
        out = []
        replies = self.z.get(
            self.keys.status(),
            timeout=timeout,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                status = P.unpack(reply.ok.payload.to_bytes())
            except P.ProtocolError:
                continue
            if not isinstance(status, dict):
                continue
            sid = status.get("id")  # (a stray session's may be anything, unhashable too)
            if self.supervisor_ids is not None and (
                not isinstance(sid, str) or sid not in self.supervisor_ids
            ):
                continue
            if reply.replier_id is not None:
                self._known.add(str(reply.replier_id.zid))
            out.append(status)
        return out

    # ------------------------------------------------------------------------------ lock-step
    def _query(self, state: dict, timeout: float):
        env = _env_of(state)
        self._sending(env, state)
        return self.z.get(
            self.keys.env(env, "evaluate"),
            payload=P.pack(state),
            timeout=timeout,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )

    def _answer(self, state: dict, replies, timeout: float, started: float) -> dict:
        """The reply of a known supervisor among a query's replies; an error reply raises.
        A reply from a session that is no known supervisor is ignored (after one look at the
        status: a supervisor that restarted has a new Zenoh id)."""
        for reply in replies:
            if not self._from_known(reply):
                continue
            if reply.ok is not None:
                return P.unpack(reply.ok.payload.to_bytes())
            raise _reply_error(reply.err.payload.to_bytes(), state)
        left = timeout - (time.monotonic() - started)
        if left > 0:  # nobody took it: wait the timeout out rather than let a retry spin
            time.sleep(left)
        raise SupervisorUnavailable(
            f"no supervisor answered env {state['env']} seq {state.get('seq')} within "
            f"{timeout} s (none is running or serves it, or access control denied the query)"
        )

    def _from_known(self, reply) -> bool:
        replier = reply.replier_id
        if replier is None:  # (Zenoh's own error replies, e.g. a timeout, name nobody)
            return reply.ok is None
        zid = str(replier.zid)
        if zid not in self._known:
            self.status(timeout=0.5)
        return zid in self._known

    def evaluate(self, state: dict, timeout: float = 1.0) -> dict:
        """Send one state to `<prefix>/<env>/evaluate` and return its feedback."""
        started = time.monotonic()
        return self._answer(state, self._query(state, timeout), timeout, started)

    def evaluate_many(self, states: list[dict], timeout: float = 1.0) -> list[dict]:
        """`evaluate` for several states (of different environments) at once: all queries
        are sent before any reply is awaited. Replies come back in the order of `states`."""
        started = time.monotonic()
        pending = [(s, self._query(s, timeout)) for s in states]
        return [self._answer(state, replies, timeout, started) for state, replies in pending]

    # ------------------------------------------------------------------------------ streaming
    def _watch(self, env) -> queue.Queue:
        key = str(env)
        with self._lock:
            box = self._inbox.get(key)
            if box is None:
                box = self._inbox[key] = queue.Queue()
                for kind in ("feedback", "errors"):
                    self._subs[f"{key}/{kind}"] = self.z.declare_subscriber(
                        self.keys.env(key, kind),
                        lambda s, kind=kind: box.put((kind, _unpacked(s))),
                    )
        return box

    def watch(self, env) -> None:
        """Subscribe to an environment's feedback and errors before publishing to it."""
        self._watch(env)

    def publish(self, state: dict) -> None:
        env = _env_of(state)
        self._watch(env)
        self._sending(env, state)
        self.put(self.keys.env(env, "state"), P.pack(state))

    def _sending(self, env: str, state: dict) -> None:
        """Note a state about to be sent: the episode of its seq. A restart (reset and
        another episode: its seq starts again, docs/protocol.md) forgets the answers kept of
        the episode before, which may have the new episode's seqs."""
        seq, episode = state.get("seq"), state.get("episode")
        sent = self._sent.setdefault(env, {})
        if state.get("reset") and env in self._episode and episode != self._episode[env]:
            sent.clear()
            self._later.pop(env, None)
        self._episode[env] = episode
        if isinstance(seq, int):
            sent.pop(seq, None)  # (re-inserted: the newest)
            sent[seq] = episode
            if len(sent) > LATER:
                del sent[next(iter(sent))]  # the oldest

    def publish_batch(self, group: str, batch: dict) -> None:
        self._watch(f"batch/{group}")
        self.put(self.keys.batch(group, "state"), P.pack(batch))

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
            if not isinstance(msg, dict):
                continue
            if kind == "errors":  # a row's error, or the whole batch's (it names no seq)
                got = msg.get("seq")
                if msg.get("code") == P.SEQ_GAP or (got is not None and got not in want):
                    continue
                raise SupervisorError(msg)
            if P.decode_native(msg["seq"]).tolist() == want:
                return msg

    def put(self, key: str, payload: bytes) -> None:
        """Publish raw bytes, blocking rather than dropping when Zenoh's queues are full."""
        self.z.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def feedback(self, env, seq: int | None = None, timeout: float = 1.0) -> dict:
        """The feedback of `env` answering exactly `seq` (without `seq`: its next one); its
        error raises SupervisorError (and one whose seq could not be read, e.g. too_large).
        Answers to other seqs are not it: earlier ones are dropped, later ones kept for a
        later call."""
        key = str(env)
        box = self._watch(key)
        later = self._later.setdefault(key, {})
        episode = None if seq is None else self._sent.get(key, {}).get(seq)

        def ours(kind: str, msg: dict) -> bool:  # (an error names no episode)
            return kind == "errors" or episode is None or msg.get("episode") == episode

        if seq is not None:
            for old in [s for s in later if s <= seq]:  # (answers to seqs asked for already)
                kept = later.pop(old)
                if old == seq and ours(*kept):
                    return self._taken(*kept)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SupervisorTimeout(f"no feedback for env {env} seq {seq} within {timeout} s")
            try:
                kind, msg = box.get(timeout=left)
            except queue.Empty:
                continue
            if not isinstance(msg, dict) or (kind == "errors" and msg.get("code") == P.SEQ_GAP):
                continue
            got = msg.get("seq")
            if seq is None or (got == seq and ours(kind, msg)):
                return self._taken(kind, msg)
            if kind == "errors" and got is None:  # (one whose seq could not be read)
                return self._taken(kind, msg)
            # an answer to a later state, asked for later: only of the next LATER seqs, so
            # that forged ones far ahead take no room from real ones
            if isinstance(got, int) and seq < got <= seq + LATER:
                later[got] = (kind, msg)

    @staticmethod
    def _taken(kind: str, msg: dict) -> dict:
        if kind == "errors":
            raise SupervisorError(msg)
        return msg
