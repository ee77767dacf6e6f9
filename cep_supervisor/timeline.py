"""The supervisor's view as a Rerun recording: what a person debugging a task model wants to see
per environment, on the `step` and `time` timelines (SPEC 6).

Entities, with `E` = `env<env>/ep<episode>` (an episode's steps restart at 0, so each episode
has its own):
- `intervals/E/situation/<name>`, `intervals/E/step/<name>`: one interval lane each
  (`rr.StateConfiguration`, static, and an `rr.StateChange` "active" at the interval's start
  event, "inactive" at its end);
- `reward/E`: the consolidated reward on the ticks that had one;
  `fired/E/<situation>/<step>/<condition>`: each fired condition's value;
  `hint/E/<action>`, `correction/E/<action>`: the corrective feedback;
- `events/E`: the interval and observation events as a text log (not the per-tick `update`);
- `world/E/tcp`, `world/E/path`, `world/E/keypoints` (COCO-17, with its skeleton),
  `world/E/target` in 3-D, robot frame.

Each kind has a subtree of its own so that the default layout (`BLUEPRINT`) can give it a view.

`Timeline` buffers rows per entity and sends them as columns, in the caller's thread
(replay); `BackgroundTimeline` hands the work to a thread of its own, so that the daemon's hot
path only puts a tuple on a queue.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .coco import BONES, NAMES
from .model import Model

log = logging.getLogger("cep_supervisor.timeline")

ACTIVE, INACTIVE = "active", "inactive"
LANE_COLOURS = {"situation": 0x42A5F5FF, "step": 0x66BB6AFF}
PATH_EVERY = 5  # ticks between updates of the TCP path


# The default layout: the interval lanes and the feedback on the left, the 3-D scene and the
# events on the right.
BLUEPRINT = rrb.Blueprint(
    rrb.Horizontal(
        rrb.Vertical(
            rrb.StateTimelineView(name="situations and steps", origin="/intervals"),
            rrb.TimeSeriesView(name="reward", origin="/reward"),
            rrb.TimeSeriesView(name="fired conditions", origin="/fired"),
            row_shares=[3, 1, 2],
        ),
        rrb.Vertical(
            rrb.Spatial3DView(name="TCP, worker, target", origin="/world"),
            rrb.TextLogView(name="events", origin="/events"),
            row_shares=[3, 2],
        ),
        column_shares=[3, 2],
    ),
    collapse_panels=True,
)


def _name(value) -> str:
    """An entity-path part: Rerun's paths split on '/', so a 'Situation/Step' keeps its parts."""
    return str(value).replace(" ", "_")


class _Rows:
    """The rows logged to one entity since the last flush, sent as one columnar chunk."""

    __slots__ = ("kind", "steps", "times", "values")

    def __init__(self, kind: str):
        self.kind = kind
        self.steps: list[int] = []
        self.times: list[float] = []
        self.values: list = []


class Timeline:
    """Writes to an .rrd file (`path`) or to a running viewer (`url`, e.g.
    rerun+http://127.0.0.1:9876/proxy). Rows are buffered per entity and sent as columns
    (`rr.send_columns`) every `flush_every` samples and at `close`: one Rerun call per entity,
    not one per value."""

    def __init__(
        self,
        model: Model,
        path: str | Path | None = None,
        url: str | None = None,
        flush_every: int = 500,
    ):
        self.model = model
        self.rec = rr.RecordingStream("cep-supervisor")
        if path is not None:
            self.rec.save(str(path))
        elif url is not None:
            self.rec.connect_grpc(url)
        else:
            raise ValueError("a Timeline needs a file path or a viewer url")
        self.rec.send_blueprint(BLUEPRINT)
        self.path = path
        self.flush_every = flush_every
        self._pending = 0
        self._rows: dict[str, _Rows] = {}
        self._styled: set[str] = set()
        self._paths: dict[str, list] = {}
        self.rec.log(
            "/",
            rr.AnnotationContext(
                [
                    rr.ClassDescription(
                        info=rr.AnnotationInfo(id=0, label="worker"),
                        keypoint_annotations=[
                            rr.AnnotationInfo(id=i, label=name) for i, name in enumerate(NAMES)
                        ],
                        keypoint_connections=list(BONES),
                    )
                ]
            ),
            static=True,
        )

    def _add(self, path: str, kind: str, step: int, t: float, value) -> None:
        rows = self._rows.get(path)
        if rows is None:
            rows = self._rows[path] = _Rows(kind)
        rows.steps.append(step)
        rows.times.append(t)
        rows.values.append(value)

    def _style(self, path: str, archetype) -> None:
        """Static properties of an entity (colours, sizes, lane labels), logged once."""
        if path not in self._styled:
            self._styled.add(path)
            self.rec.log(path, archetype, static=True)

    # ---------------------------------------------------------------------------------- tick
    def log(self, sample, feedback: dict, events: list[dict]) -> None:
        """One judged sample: the state (a protocol.StateSample), its feedback map and events."""
        base = f"env{_name(sample.env)}/ep{int(sample.episode)}"
        step = int(sample.step)
        t = float(sample.t) if sample.t is not None else step * self.model.dt
        for ev in events:
            self._event(base, step, t, ev)
        if feedback.get("has_reward"):
            self._add(f"reward/{base}", "scalar", step, t, float(feedback["reward"]))
        for f in feedback.get("fired", ()):
            path = f"fired/{base}/{_name(f['solution'])}/{_name(f['condition'])}"
            self._add(path, "scalar", step, t, float(f["value"]))
        names = self.model.action_names
        for kind in ("hint", "correction"):
            values = feedback.get(kind) or ()
            if any(values):
                for name, value in zip(names, values, strict=False):
                    self._add(f"{kind}/{base}/{name}", "scalar", step, t, float(value))
        self._world(base, step, t, sample.fields)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def _event(self, base: str, step: int, t: float, ev: dict) -> None:
        kind, element, name = ev["kind"], ev["element"], ev["name"]
        if kind == "update":
            return  # every tick of a present observation: no news
        self._add(f"events/{base}", "text", step, t, f"{kind} {element} {name}")
        if element not in LANE_COLOURS or kind not in ("start", "end"):
            return
        lane = f"intervals/{base}/{element}/{_name(name)}"
        self._style(
            lane,
            rr.StateConfiguration(
                values=[ACTIVE, INACTIVE],
                labels=[name, ""],
                colors=[LANE_COLOURS[element], 0x00000000],
                visible=[True, False],
            ),
        )
        self._add(lane, "state", step, t, ACTIVE if kind == "start" else INACTIVE)

    def _world(self, base: str, step: int, t: float, fields: dict) -> None:
        tcp = fields.get("tcp")
        if tcp is not None and np.shape(tcp) == (3,):
            tcp = np.asarray(tcp, dtype=np.float64)
            self._style(
                f"world/{base}/tcp", rr.Points3D.from_fields(radii=0.006, colors=0xFFA726FF)
            )
            self._add(f"world/{base}/tcp", "points", step, t, (tcp[None], None))
            path = self._paths.setdefault(base, [])
            if step == 0:
                path.clear()
            path.append(tcp)
            if len(path) > 1 and step % PATH_EVERY == 0:
                self._add(f"world/{base}/path", "strip", step, t, np.array(path))
        keypoints = fields.get("keypoints")
        if keypoints is not None and np.shape(keypoints) == (17, 3):
            kp = np.asarray(keypoints, dtype=np.float64)
            seen = np.isfinite(kp).all(axis=1)
            self._style(f"world/{base}/keypoints", rr.Points3D.from_fields(radii=0.01, class_ids=0))
            self._add(
                f"world/{base}/keypoints", "points", step, t, (kp[seen], np.flatnonzero(seen))
            )
        target = fields.get("target")
        if target is not None and np.shape(target) == (2,) and np.isfinite(target).all():
            self._style(
                f"world/{base}/target",
                rr.Boxes3D.from_fields(half_sizes=[[0.02, 0.02, 0.02]], colors=0xE53935FF),
            )
            self._add(
                f"world/{base}/target", "box", step, t, [float(target[0]), float(target[1]), 0.02]
            )

    # --------------------------------------------------------------------------------- flush
    def flush(self) -> None:
        """Send what is buffered, one columnar chunk per entity."""
        for path, rows in self._rows.items():
            indexes = [
                rr.TimeColumn("step", sequence=rows.steps),
                rr.TimeColumn("time", duration=rows.times),
            ]
            self.rec.send_columns(path, indexes=indexes, columns=self._columns(rows))
        self._rows.clear()
        self._pending = 0

    @staticmethod
    def _columns(rows: _Rows):
        v = rows.values
        if rows.kind == "scalar":
            return rr.Scalars.columns(scalars=np.array(v, dtype=np.float64))
        if rows.kind == "text":
            return rr.TextLog.columns(text=v)
        if rows.kind == "state":
            return rr.StateChange.columns(state=v)
        if rows.kind == "box":
            return rr.Boxes3D.columns(centers=np.array(v))
        if rows.kind == "strip":
            return rr.LineStrips3D.columns(strips=v)
        # points: (positions, keypoint ids or None) per row, a varying number per row
        positions = np.concatenate([p for p, _ in v]).reshape(-1, 3)
        lengths = [len(p) for p, _ in v]
        if v[0][1] is None:
            return rr.Points3D.columns(positions=positions).partition(lengths)
        ids = np.concatenate([k for _, k in v]).astype(np.uint16)
        return rr.Points3D.columns(positions=positions, keypoint_ids=ids).partition(lengths)

    def close(self) -> None:
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


class BackgroundTimeline:
    """A Timeline fed through a queue by one thread of its own; `submit` never blocks on
    Rerun. `close` logs what is queued, then closes the recording."""

    _STOP = object()

    def __init__(self, timeline: Timeline, max_queue: int = 100_000):
        self.timeline = timeline
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="cep-rerun", daemon=True)
        self._thread.start()

    def submit(self, sample, feedback: dict, events: list[dict]) -> None:
        try:
            self._queue.put_nowait((sample, feedback, events))
        except queue.Full:
            self.dropped += 1  # the viewer is behind: never make the supervisor wait

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._STOP:
                return
            try:
                self.timeline.log(*item)
            except Exception:  # noqa: BLE001 - a bad sample must not end the logging thread
                log.exception("could not log a sample to Rerun")

    def close(self) -> None:
        self._queue.put(self._STOP)
        self._thread.join(timeout=60)
        self.timeline.close()
        if self.dropped:
            log.warning("%d samples were not logged to Rerun (the queue was full)", self.dropped)
