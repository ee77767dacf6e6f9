"""The supervisor's view as a Rerun recording: what a person debugging a task model wants to see
per environment, on the `step` and `time` timelines (docs/timeline.md).

Entities, with `E` = `env<env>/ep<episode>` (an episode's steps restart at 0, so each episode
has its own):
- `intervals/E/situation/<name>`, `intervals/E/step/<name>`: one interval lane each
  (`rr.StateConfiguration`, static, and an `rr.StateChange` "active" at the interval's start
  event, "inactive" at its end);
- `reward/E`: the consolidated reward on the ticks that had one;
  `fired/E/<situation>/<step>/<condition>`: each fired condition's value;
  `hint/E/<action>`, `correction/E/<action>`: the corrective feedback;
- `events/E`: the interval and observation events as a text log (not the per-tick `update`);
- `world/E/...`: the task's world in 3-D, drawn by a view: by default (`FieldsView`) each
  FUZZY observation's field as a point and its path, and each field declared `[K, 3]` as K
  points; a task can bring its own (a `View`: the reference task's draws the worker's COCO-17
  skeleton and the place target), named by the model's `[model] view` or `--view`, and found
  among the installed views (entry points `cep_supervisor.views`) or as `module:callable`.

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

from ..lang import Model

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
        view=None,
    ):
        self.model = model
        self.view = view if view is not None else FieldsView(model)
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
        self.view.setup(self)

    def add(self, path: str, kind: str, step: int, t: float, value) -> None:
        """Buffer one row of an entity: kind "scalar", "text", "state", "points" ((positions,
        keypoint ids or None)), "strip" (a line strip) or "box" (a centre)."""
        rows = self._rows.get(path)
        if rows is None:
            rows = self._rows[path] = _Rows(kind)
        rows.steps.append(step)
        rows.times.append(t)
        rows.values.append(value)

    def style(self, path: str, archetype) -> None:
        """Static properties of an entity (colours, sizes, lane labels), logged once."""
        if path not in self._styled:
            self._styled.add(path)
            self.rec.log(path, archetype, static=True)

    # ---------------------------------------------------------------------------------- tick
    def log(self, sample, feedback: dict, events: list[dict]) -> None:
        """One judged sample: the state (a protocol.StateSample), its feedback map and events."""
        env = sample.env  # an environment named by text keeps its name: env3, or switch-side-0
        base = f"{_name(env) if isinstance(env, str) else f'env{env}'}/ep{int(sample.episode)}"
        step = int(sample.step)
        t = float(sample.t) if sample.t is not None else step * self.model.dt
        for ev in events:
            self._event(base, step, t, ev)
        if feedback.get("has_reward"):
            self.add(f"reward/{base}", "scalar", step, t, float(feedback["reward"]))
        for f in feedback.get("fired", ()):
            path = f"fired/{base}/{_name(f['solution'])}/{_name(f['condition'])}"
            self.add(path, "scalar", step, t, float(f["value"]))
        names = self.model.action_names
        for kind in ("hint", "correction"):
            values = feedback.get(kind) or ()
            if any(values):
                for name, value in zip(names, values, strict=False):
                    self.add(f"{kind}/{base}/{name}", "scalar", step, t, float(value))
        self.view.log(self, base, step, t, sample.fields)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def _event(self, base: str, step: int, t: float, ev: dict) -> None:
        kind, element, name = ev["kind"], ev["element"], ev["name"]
        if kind == "update":
            return  # every tick of a present observation: no news
        self.add(f"events/{base}", "text", step, t, f"{kind} {element} {name}")
        if element not in LANE_COLOURS or kind not in ("start", "end"):
            return
        lane = f"intervals/{base}/{element}/{_name(name)}"
        self.style(
            lane,
            rr.StateConfiguration(
                values=[ACTIVE, INACTIVE],
                labels=[name, ""],
                colors=[LANE_COLOURS[element], 0x00000000],
                visible=[True, False],
            ),
        )
        self.add(lane, "state", step, t, ACTIVE if kind == "start" else INACTIVE)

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


class View:
    """How a task's world is drawn in 3-D: `setup` once (static entities, annotation
    contexts), `log` for every judged sample (its entities under `world/<base>/`, through
    `timeline.add` and `timeline.style`)."""

    def setup(self, timeline: Timeline) -> None:
        pass

    def log(self, timeline: Timeline, base: str, step: int, t: float, fields: dict) -> None:
        pass


class PathView(View):
    """Draws 3-D points of named fields, and keeps the path of some of them per episode."""

    PATH_EVERY = PATH_EVERY

    def __init__(self) -> None:
        self._paths: dict[tuple[str, str], list] = {}

    def point(self, timeline, base, step, t, name, value, colour, path=None, radius=0.006):
        """A 3-D field as a point at `world/<base>/<name>`, and with `path` (an entity name)
        its path in this episode as a line strip, updated every PATH_EVERY ticks."""
        if value is None or np.shape(value) != (3,):
            return
        point = np.asarray(value, dtype=np.float64)
        entity = f"world/{base}/{name}"
        timeline.style(entity, rr.Points3D.from_fields(radii=radius, colors=colour))
        timeline.add(entity, "points", step, t, (point[None], None))
        if path is None:
            return
        kept = self._paths.setdefault((base, name), [])
        if step == 0:
            kept.clear()
        kept.append(point)
        if len(kept) > 1 and step % self.PATH_EVERY == 0:
            timeline.add(f"world/{base}/{path}", "strip", step, t, np.array(kept))


class FieldsView(PathView):
    """The default view, from the model alone: each FUZZY observation's field as a point with
    its path, and each field the model declares `[K, 3]` as K points."""

    COLOURS = (0xFFA726FF, 0x26C6DAFF, 0xAB47BCFF, 0x9CCC65FF)

    def __init__(self, model: Model) -> None:
        super().__init__()
        self.paths = sorted({o.fuzzy_field for o in model.observations.values() if o.fuzzy_field})
        self.clouds = sorted(
            name
            for name, shape in (model.fields or {}).items()
            if len(shape) == 2 and shape[1] == 3 and name not in self.paths
        )

    def log(self, timeline: Timeline, base: str, step: int, t: float, fields: dict) -> None:
        for k, name in enumerate(self.paths):
            colour = self.COLOURS[k % len(self.COLOURS)]
            self.point(timeline, base, step, t, name, fields.get(name), colour, f"{name}_path")
        for name in self.clouds:
            value = fields.get(name)
            if value is None or np.ndim(value) != 2 or np.shape(value)[1] != 3:
                continue
            points = np.asarray(value, dtype=np.float64)
            points = points[np.isfinite(points).all(axis=1)]
            entity = f"world/{base}/{name}"
            timeline.style(entity, rr.Points3D.from_fields(radii=0.01))
            timeline.add(entity, "points", step, t, (points, None))


VIEW_ENTRY_POINTS = "cep_supervisor.views"


def load_view(name: str | None, model: Model, trust_model: bool = True) -> View:
    """The view called `name` (an installed view, or `module:callable`), made for the model;
    None: the model's own `[model] view`, else `FieldsView`. Without `trust_model` (a model
    read from a recording), the model's own view may only be an installed one: a
    `module:callable` is Python code it would import."""
    if not name and model.view and not trust_model:
        from importlib.metadata import entry_points

        if not any(ep.name == model.view for ep in entry_points(group=VIEW_ENTRY_POINTS)):
            raise ValueError(
                f"the recorded model's view {model.view[:80]!r} is not an installed view and "
                "is refused: the model is untrusted (give --view, or --trust-observers)"
            )
    name = name or model.view
    if not name:
        return FieldsView(model)
    from importlib import import_module
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=VIEW_ENTRY_POINTS) if ep.name == name]
    if found:
        factory = found[0].load()
    elif ":" in name:
        module, _, attr = name.partition(":")
        factory = getattr(import_module(module), attr)
    else:
        known = sorted(ep.name for ep in entry_points(group=VIEW_ENTRY_POINTS))
        raise ValueError(
            f"no timeline view {name!r}; installed: {', '.join(known) or 'none'}, or give "
            "module:callable"
        )
    return factory(model)
