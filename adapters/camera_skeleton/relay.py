"""The skeleton feed over Zenoh.

Key expressions (prefix `cep`, as the wire protocol's):
- `cep/<env>/skeleton/truth`: what the camera sees, from the simulation (ground truth);
- `cep/<env>/skeleton`: what the tracker reports, from the feed.

Both carry one frame as a msgpack map: `v` (1), `env`, `t` (s), `frame` (the sender's tick or
frame number, echoed back), `reset` (a new episode), `keypoints` (17 entries `[x, y, z,
confidence]`, nil where not tracked), and in a truth frame `tcp` [3] (where the robot is, for
misidentification). `SkeletonRelay` answers every truth frame with one tracked frame;
`ZenohSkeleton` is the simulation's side (a `SkeletonFeed`), lock-step: it sends the truth of a
tick and waits for that tick's tracked frame. `publish_recording` sends a recorded keypoint
file to `cep/<env>/skeleton` at its pace.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import zenoh

from cep_supervisor.service import protocol as P

from .feed import CameraSkeleton, FaultConfig
from .recorded import read_keypoints
from .selffilter import DEFAULT_FILTER, FilterConfig

log = logging.getLogger("cep_supervisor.skeleton")

DEFAULT_SKELETON_LISTEN = "tcp/127.0.0.1:7448"  # the relay's own endpoint, beside the daemon's


class FrameError(ValueError):
    """A skeleton frame message that is not in the documented form: says which field."""


def frame_message(env, t: float, frame: int, keypoints: np.ndarray, **extra) -> dict:
    """A frame map; keypoints (17, 3) (confidence 1 where finite) or (17, 4); NaN as nil."""
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape[-1] == 3:
        conf = np.where(np.isfinite(kp).all(axis=-1), 1.0, np.nan)
        kp = np.concatenate([kp, conf[:, None]], axis=1)
    rows = [None if not np.isfinite(k[:3]).all() else [float(v) for v in k] for k in kp]
    msg = {"v": P.VERSION, "env": env, "t": float(t), "frame": int(frame), "keypoints": rows}
    msg.update(extra)
    return msg


def parse_frame(msg) -> tuple[dict, np.ndarray]:
    """(the map, keypoints (17, 4) with NaN where not tracked); raises FrameError."""
    if not isinstance(msg, dict):
        raise FrameError("a frame must be a map")
    if msg.get("v") != P.VERSION:
        raise FrameError(f"field 'v' must be {P.VERSION}")
    for key in ("env", "t", "frame", "keypoints"):
        if key not in msg:
            raise FrameError(f"missing field {key!r}")
    if not isinstance(msg["t"], int | float) or not np.isfinite(msg["t"]):
        raise FrameError("field 't' must be a finite number of seconds")
    kps = msg["keypoints"]
    if not isinstance(kps, list) or len(kps) != 17:
        raise FrameError("field 'keypoints' must be a list of 17 entries")
    out = np.full((17, 4), np.nan)
    for i, kp in enumerate(kps):
        if kp is None:
            continue
        try:
            out[i] = [np.nan if v is None else float(v) for v in kp]
        except (TypeError, ValueError):
            raise FrameError(f"field 'keypoints[{i}]' must be [x, y, z, confidence]") from None
    return msg, out


class SkeletonRelay:
    """The feed as a service: every truth frame in, one tracked frame out, per environment.
    Each environment has its own tracker state and its own random stream (seed, env), and its
    own robot self-filter (from the truth frame's `tcp`; None: off)."""

    def __init__(
        self,
        session: zenoh.Session,
        config: FaultConfig,
        prefix="cep",
        seed=0,
        self_filter: FilterConfig | None = DEFAULT_FILTER,
    ):
        self.z = session
        self.config = config
        self.self_filter = self_filter
        self.prefix = prefix
        self.seed = seed
        self._feeds: dict[str, tuple[CameraSkeleton, np.random.Generator]] = {}
        self.counters = {"frames_in": 0, "frames_out": 0, "rejected": 0}
        self._lock = threading.Lock()
        self._closed = False
        self._sub = session.declare_subscriber(f"{prefix}/*/skeleton/truth", self._on_truth)

    def _feed(self, env) -> tuple[CameraSkeleton, np.random.Generator]:
        key = str(env)
        if key not in self._feeds:
            rng = np.random.default_rng([self.seed, zlib.crc32(key.encode())])
            feed = CameraSkeleton(1, self.config, self_filter=self.self_filter)
            feed.reset([0], rng)
            self._feeds[key] = (feed, rng)
        return self._feeds[key]

    def _on_truth(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if self._closed:  # (a callback that came as the relay closed: not taken)
                return
            self.counters["frames_in"] += 1
            try:
                msg, truth = parse_frame(P.unpack(sample.payload.to_bytes()))
                tcp = np.asarray(msg.get("tcp", [np.nan] * 3), dtype=np.float64).reshape(3)
            except (FrameError, P.ProtocolError, ValueError, TypeError) as exc:
                self.counters["rejected"] += 1
                log.warning("rejected a truth frame on %s: %s", sample.key_expr, exc)
                return
            feed, rng = self._feed(msg["env"])
            if msg.get("reset"):
                feed.reset([0], rng)
            seen = feed.observe(truth[None], np.array([0]), np.array([msg["t"]]), tcp[None])
            out = np.concatenate([seen[0], feed.confidence[0][:, None]], axis=1)
            reply = frame_message(msg["env"], msg["t"], msg["frame"], out)
            self.z.put(
                f"{self.prefix}/{msg['env']}/skeleton",
                P.pack(reply),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self.counters["frames_out"] += 1

    def close(self) -> None:
        """Stop taking frames. Returns once a frame under way is answered, so that the
        counters then say what was taken in and answered (Zenoh's undeclare does not wait
        for a callback that runs)."""
        self._sub.undeclare()
        with self._lock:
            self._closed = True

    def serve_forever(self, ready=None) -> dict:
        """Relay until SIGINT or SIGTERM (`ready()` once their handlers are set), then
        close; returns the counters. From the main thread (Python's signal handlers)."""
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        if ready is not None:
            ready()
        # (a signal may come to one of Zenoh's threads: the main thread then learns of it
        # only when it runs again, so it wakes twice a second rather than wait without end)
        while not stop.wait(0.5):
            pass
        self.close()
        return self.counters


class ZenohSkeleton:
    """The simulation's side of the relay (a `SkeletonFeed`): row r is environment
    `env_base + r`; each tick it sends the truth and waits for the tracked frame."""

    def __init__(
        self, session: zenoh.Session, env_base=0, prefix="cep", timeout=2.0, control_dt=0.01
    ):
        self.z = session
        self.env_base = env_base
        self.control_dt = control_dt
        self.prefix = prefix
        self.timeout = timeout
        self._boxes: dict[int, queue.Queue] = {}
        self._subs = []
        self._reset: set[int] = set()
        self._owns_session = False

    @classmethod
    def connect(cls, endpoint: str = DEFAULT_SKELETON_LISTEN, **kw) -> ZenohSkeleton:
        """A feed on a session of its own, connected to the relay at `endpoint`."""
        from cep_supervisor.service.transport import ZenohOptions, make_config

        options = ZenohOptions(connect=[endpoint])
        feed = cls(zenoh.open(make_config(options, default_listen=False)), **kw)
        feed._owns_session = True
        return feed

    def _box(self, env: int) -> queue.Queue:
        if env not in self._boxes:
            box = self._boxes[env] = queue.Queue()
            self._subs.append(
                self.z.declare_subscriber(
                    f"{self.prefix}/{env}/skeleton",
                    lambda s: box.put(P.unpack(s.payload.to_bytes())),
                )
            )
        return self._boxes[env]

    def reset(self, rows, rng) -> None:
        self._reset.update(int(r) for r in np.atleast_1d(rows))

    def observe(self, truth, rows, t, tcp) -> np.ndarray:
        rows = np.atleast_1d(rows)
        ticks = np.rint(np.asarray(t) / self.control_dt).astype(np.int64)
        for i, r in enumerate(rows):
            env = self.env_base + int(r)
            self._box(env)
            msg = frame_message(
                env, t[i], ticks[i], truth[i], reset=int(r) in self._reset, tcp=tcp[i].tolist()
            )
            self.z.put(
                f"{self.prefix}/{env}/skeleton/truth",
                P.pack(msg),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        self._reset.difference_update(int(r) for r in rows)
        out = np.empty((len(rows), 17, 3))
        for i, r in enumerate(rows):
            out[i] = self._await(self.env_base + int(r), int(ticks[i]))
        return out

    def _await(self, env: int, frame: int) -> np.ndarray:
        box = self._box(env)
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"no skeleton frame {frame} for env {env} within {self.timeout} s "
                    "(is `cep-supervisor skeleton` running?)"
                )
            try:
                msg = box.get(timeout=left)
            except queue.Empty:
                continue
            if msg.get("frame") == frame:
                _, kp = parse_frame(msg)
                return kp[:, :3]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._owns_session:
            self.z.close()
            self._owns_session = False


def publish_recording(
    session: zenoh.Session,
    path: str | Path,
    env,
    config: FaultConfig,
    *,
    prefix: str = "cep",
    fps: float = 30.0,
    seed: int = 0,
    realtime: bool = True,
    loops: int = 1,
) -> int:
    """Send a recorded keypoint file, through the faults, to `<prefix>/<env>/skeleton`, at the
    recorded pace (or as fast as possible). Returns the number of frames sent."""
    times, frames = read_keypoints(path, fps)
    period = times[-1] - times[0] + (np.median(np.diff(times)) if len(times) > 1 else 1 / fps)
    feed = CameraSkeleton(1, config)
    feed.reset([0], np.random.default_rng(seed))
    key = f"{prefix}/{env}/skeleton"
    start = time.monotonic()
    sent = 0
    for loop in range(loops):
        for i, (t, frame) in enumerate(zip(times, frames, strict=True)):
            at = loop * period + t - times[0]
            if realtime:
                time.sleep(max(0.0, start + at - time.monotonic()))
            tcp = np.full((1, 3), np.nan)
            seen = feed.observe(frame[None], np.array([0]), np.array([at]), tcp)
            out = np.concatenate([seen[0], feed.confidence[0][:, None]], axis=1)
            session.put(key, P.pack(frame_message(env, at, loop * len(times) + i, out)))
            sent += 1
    return sent
