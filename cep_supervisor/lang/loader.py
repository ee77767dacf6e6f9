"""Load a TOML model file and compile it into a checked, typed `Model` (docs/language.md).

Every problem is collected as a `Diagnostic` with the file, line, column and key path; loading
raises one `ModelError` that carries them all, so `cep-supervisor check` can list every mistake
of a model at once. Nothing from the file is ever evaluated as Python.
"""

from __future__ import annotations

import hashlib
import importlib
import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from . import checker as C
from . import ir
from . import syntax as S
from .model import Condition, Correction, Element, Model, Observation, Shaping, Solution
from .sourcemap import KeyPath, SourceMap, format_path

MODES = ("every", "once")
DEFAULT_EPSILON = 0.005  # metres
_TYPE_NAMES = {
    int: "whole number",
    float: "number",
    str: "string",
    dict: "table",
    list: "list",
    bool: "boolean",
}
TERMINATES = ("success", "failure")


@dataclass
class Diagnostic:
    file: str
    line: int | None
    column: int | None
    path: str
    message: str
    refused_observer: bool = False  # an observer refused because the model is untrusted

    def __str__(self) -> str:
        where = self.file
        if self.line is not None:
            where += f":{self.line}:{self.column}"
        at = f" (at {self.path})" if self.path else ""
        return f"{where}: error: {self.message}{at}"


class ModelError(Exception):
    """A model does not compile; `diagnostics` lists every problem found."""

    def __init__(self, diagnostics: list[Diagnostic]):
        self.diagnostics = diagnostics
        super().__init__("\n".join(str(d) for d in diagnostics))


def builtin_models() -> list[str]:
    folder = resources.files("cep_supervisor").joinpath("models")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve_model_path(name_or_path: str | Path) -> Path:
    """A path as given, or the file of a built-in model by its name."""
    path = Path(name_or_path)
    if path.exists():
        return path
    folder = resources.files("cep_supervisor").joinpath("models")
    candidate = folder.joinpath(f"{name_or_path}.toml")
    if candidate.is_file():
        return Path(str(candidate))
    known = ", ".join(builtin_models())
    raise FileNotFoundError(
        f"no model file {str(name_or_path)!r} and no built-in model of that "
        f"name (built-in: {known})"
    )


def load_model(name_or_path: str | Path) -> Model:
    """Load and compile a model file, or a built-in model by name (e.g. "hri_disassembly")."""
    path = resolve_model_path(name_or_path)
    return compile_model(path.read_text(encoding="utf-8"), source=str(path))


def compile_model(text: str, source: str = "<string>", *, allow_observers: bool = True) -> Model:
    """Compile model text; raises ModelError listing every problem. `allow_observers=False`
    refuses the Python observers (`observer = "module:function"`) a model names, without
    importing them: for a model from an untrusted source (a recording from elsewhere)."""
    return ModelLoader(text, source, allow_observers=allow_observers).run()


# ------------------------------------------------------------------------------------ loader
class ModelLoader:
    """One pass over a model file: every table checked, every expression type-checked."""

    def __init__(self, text: str, source: str, *, allow_observers: bool = True):
        self.text = text
        self.source = source
        self.allow_observers = allow_observers
        self.map = SourceMap(text)
        self.diags: list[Diagnostic] = []
        self.builder = ir.Builder()

    # error reporting -------------------------------------------------------------------------
    def error(self, path: KeyPath, message: str, inner: tuple[int, int] | None = None) -> None:
        pos = self.map.locate(path)
        line = col = None
        if pos is not None:
            line, col = pos
            if inner is not None:  # a position in the string's text: where it is in the file
                iline, icol = inner
                opening = self.text.splitlines()[line - 1][col - 1 :]  # as SourceMap counts
                quotes = 3 if opening.startswith(('"""', "'''")) else 1
                if quotes == 3 and opening[3:] == "":
                    line += 1  # a newline right after the opening quotes is not the string's
                    col = 1 - quotes  # ... and its first line starts a line of the file
                if iline <= 1:
                    col = col + quotes + (icol - 1)
                else:
                    line, col = line + iline - 1, icol
        self.diags.append(Diagnostic(self.source, line, col, format_path(path), message))

    def expect(self, table: dict, key: str, types, path: KeyPath, required=False, default=None):
        """The value of `key`, checked to be one of `types` (or reported and `default`)."""
        if key not in table:
            if required:
                self.error(path, f"missing required key {key!r}")
            return default
        value = table[key]
        if isinstance(value, bool) and bool not in types:
            ok = False
        else:
            ok = isinstance(value, types)
        if not ok:
            shown = [t for t in types if not (t is int and float in types)]  # a number, then
            names = " or ".join(dict.fromkeys(_TYPE_NAMES.get(t, t.__name__) for t in shown))
            got = _TYPE_NAMES.get(type(value), type(value).__name__)
            self.error(path + (key,), f"{key!r} must be a {names}, got a {got}")
            return default
        return value

    def unknown_keys(self, table: dict, allowed: tuple, path: KeyPath) -> None:
        for key in table:
            if key not in allowed:
                hint = C.suggest(key, allowed)
                self.error(
                    path + (key,), f"unknown key {key!r}{hint}; allowed: {', '.join(allowed)}"
                )

    def parse(self, text, path: KeyPath, start: str) -> S.Node | None:
        if not isinstance(text, str):
            self.error(path, f"expected a string, got {type(text).__name__}")
            return None
        try:
            return S.parse(text, start)
        except S.SyntaxProblem as exc:
            self.error(path, f"syntax error: {exc.message}", (exc.line, exc.column))
            return None

    def check(
        self, text, path: KeyPath, scope: C.Scope, want: str, what: str = "a property"
    ) -> ir.Node | None:
        tree = self.parse(text, path, "constraint" if want == ir.BOOL else "expression")
        if tree is None:
            return None
        checker = C.Checker(self.builder, self.dt)
        try:
            if want == ir.BOOL:
                return checker.boolean(tree, scope)
            node = checker.number(tree, scope)
            if node.shape not in (None, ()):
                self.error(
                    path,
                    f"{what} is a scalar; this expression has shape {node.shape}",
                    (tree.line, tree.column),
                )
                return None
            return node
        except C.TypeProblem as exc:
            if exc.message:  # an empty message: a consequence of an error reported already
                self.error(path, exc.message, (exc.line, exc.column))
            return None

    # the passes ------------------------------------------------------------------------------
    def run(self) -> Model:
        try:
            doc = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as exc:
            msg = str(exc)
            where = re.search(r"\(at line (\d+), column (\d+)\)", msg)
            line, col = (int(where[1]), int(where[2])) if where else (None, None)
            msg = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
            msg = re.sub(r"\s*\(at end of document\)", " at the end of the file", msg)
            raise ModelError([Diagnostic(self.source, line, col, "", f"TOML: {msg}")]) from None
        self.unknown_keys(
            doc,
            ("model", "action", "fields", "observations", "steps", "situations", "solutions"),
            (),
        )
        model_t = self.model_table = self.expect(
            doc, "model", (dict,), (), required=True, default={}
        )
        self.unknown_keys(
            model_t,
            ("name", "dt", "description", "view", "instances", "shaping", "gamma"),
            ("model",),
        )
        name = self.expect(model_t, "name", (str,), ("model",), required=True, default="?")
        view = self.expect(model_t, "view", (str,), ("model",))
        dt = self.expect(model_t, "dt", (int, float), ("model",), default=0.01)
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            self.error(("model", "dt"), f"dt must be a positive number of seconds, got {dt!r}")
            dt = 0.01
        self.dt = float(dt)
        actions = self._action(doc)
        fields = self._fields(doc)
        observations = self._observations(doc, fields)
        # every property a model names counts as declared, even one whose expression failed to
        # compile: its error is reported once, not again at every reference
        self.obs_props = {
            name: dict.fromkeys(
                list(spec.get("properties", {}))
                if isinstance(spec.get("properties"), dict)
                else [],
                (),
            )
            for name, spec in doc.get("observations", {}).items()
            if isinstance(spec, dict)
        }
        for o in observations.values():
            self.obs_props.setdefault(o.name, {}).update(dict.fromkeys(o.properties, ()))
        self.obs_kinds = {
            o.name: ("fuzzy" if o.fuzzy_field else "observation") for o in observations.values()
        }
        self.step_names = self._names(doc, "steps")
        self.situation_names = self._names(doc, "situations")
        steps = self._elements(doc, "steps", "step")
        situations = self._elements(doc, "situations", "situation")
        self.gammas: list[tuple[float, KeyPath]] = []  # every valid gamma, where it is written
        self.model_gamma = self._gamma(model_t, ("model",))
        shaping = self._shaping(
            model_t, ("model",), self._scope(self._instances(model_t, ("model",)), prev=False)
        )
        solutions = self._solutions(doc, actions[0])
        if self.diags:
            raise ModelError(self.diags)
        model = Model(
            name=name,
            dt=self.dt,
            action_names=actions[0],
            action_low=actions[1],
            action_high=actions[2],
            fields=fields,
            observations=observations,
            steps=steps,
            situations=situations,
            solutions=solutions,
            source=self.source,
            sha256=hashlib.sha256(self.text.encode()).hexdigest(),
            text=self.text,
            view=view,
            shaping=shaping,
        )
        used_steps = {s.step for s in solutions}
        for step in steps:
            if step not in used_steps:
                model.warnings.append(
                    f"step {step!r} is in no solution, so it is never interpreted"
                )
        return model

    def _action(self, doc):
        table = self.expect(doc, "action", (dict,), (), required=True, default={})
        path = ("action",)
        self.unknown_keys(table, ("names", "low", "high"), path)
        names = self.expect(table, "names", (list,), path, required=True, default=[])
        if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            self.error(path + ("names",), "action names must be distinct strings")
            names = []
        bounds = []
        for key, fill in (("low", -math.inf), ("high", math.inf)):
            values = self.expect(table, key, (list,), path, default=[fill] * len(names))
            ok = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
            if not ok or len(values) != len(names):
                self.error(path + (key,), f"{key!r} must be {len(names)} numbers, one per action")
                values = [fill] * len(names)
            bounds.append([float(v) for v in values])
        if any(lo > hi for lo, hi in zip(*bounds, strict=True)):
            self.error(path + ("low",), "each low bound must be <= its high bound")
        return names, bounds[0], bounds[1]

    def _fields(self, doc):
        """Optional `[fields]` table: field name -> shape (list of ints, [] for a scalar)."""
        if "fields" not in doc:
            return None
        table = self.expect(doc, "fields", (dict,), (), default={})
        out = {}
        for key, shape in table.items():
            if not isinstance(shape, list) or not all(
                isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape
            ):
                self.error(
                    ("fields", key),
                    "a field's shape is a list of positive integers ([] for a scalar)",
                )
                continue
            out[key] = tuple(shape)
        return out

    def _names(self, doc, section: str) -> set[str]:
        table = doc.get(section, {})
        return set(table) if isinstance(table, dict) else set()

    def _observations(self, doc, fields) -> dict[str, Observation]:
        table = self.expect(doc, "observations", (dict,), (), default={})
        out = {}
        for name, spec in table.items():
            path = ("observations", name)
            if not isinstance(spec, dict):
                self.error(path, "an observation is a table")
                continue
            self.unknown_keys(
                spec, ("present", "pending", "properties", "fuzzy", "epsilon", "observer"), path
            )
            scope = C.Scope("property", fields=fields)
            pending = self.expect(spec, "pending", (int,), path, default=0)
            if isinstance(pending, int) and pending < 0:
                self.error(path + ("pending",), "pending must be >= 0 ticks")
                pending = 0
            present = None
            if "present" in spec:
                present = self.check(spec["present"], path + ("present",), scope, ir.BOOL)
            fuzzy = self.expect(spec, "fuzzy", (str,), path)
            if fuzzy is not None and fields is not None and fuzzy not in fields:
                self.error(path + ("fuzzy",), f"unknown field {fuzzy!r}{C.suggest(fuzzy, fields)}")
            elif fuzzy is not None and fields is not None and fields[fuzzy] != (3,):
                self.error(
                    path + ("fuzzy",),
                    f"a trajectory needs a 3-D field; {fuzzy!r} has shape {list(fields[fuzzy])}",
                )
            epsilon = self.expect(spec, "epsilon", (int, float), path, default=DEFAULT_EPSILON)
            if "epsilon" in spec and fuzzy is None:
                self.error(
                    path + ("epsilon",), "epsilon belongs to FUZZY observations (fuzzy = ...)"
                )
            if not (isinstance(epsilon, int | float) and epsilon >= 0 and math.isfinite(epsilon)):
                self.error(path + ("epsilon",), "epsilon is a distance >= 0 in metres")
                epsilon = DEFAULT_EPSILON
            observer = None
            if "observer" in spec:
                observer = self._observer(spec["observer"], path + ("observer",))
            props = {}
            ptable = self.expect(spec, "properties", (dict,), path, default={})
            for pname, expr in ptable.items():
                node = self.check(expr, path + ("properties", pname), scope, ir.NUM)
                if node is not None:
                    props[pname] = node
            if observer is not None:
                for pname in getattr(observer, "properties", ()):
                    props.setdefault(
                        pname,
                        self.builder.make(ir.ObserverProp, shape=(), observation=name, prop=pname),
                    )
            out[name] = Observation(name, props, present, pending, fuzzy, observer, float(epsilon))
        return out

    def _observer(self, ref, path: KeyPath):
        """`module:function`: a domain observer; `function.properties` names what it returns."""
        if not isinstance(ref, str) or ref.count(":") != 1:
            self.error(path, "an observer is named 'module:function'")
            return None
        if not self.allow_observers:
            self.error(
                path,
                f"observer {ref[:80]!r} is refused: the model is untrusted, and an observer is "
                "Python code it would import",
            )
            self.diags[-1].refused_observer = True
            return None
        module, func = ref.split(":")
        try:
            obj = getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as exc:
            self.error(path, f"cannot load observer {ref!r}: {exc}")
            return None
        if not callable(obj) or not getattr(obj, "properties", None):
            self.error(
                path,
                f"observer {ref!r} must be callable with a `properties` tuple naming "
                "the properties it returns",
            )
            return None
        return obj

    def _instances(self, spec: dict, path: KeyPath, base: dict | None = None) -> dict:
        out = dict(base or {})
        table = self.expect(spec, "instances", (dict,), path, default={})
        for inst, ref in table.items():
            ipath = path + ("instances", inst)
            if not isinstance(ref, str):
                self.error(
                    ipath, "an instance refers to a string such as 'Robot' or 'STEPS::Extract'"
                )
                continue
            prefix, _, target = ref.rpartition("::")
            if prefix == "STEPS":
                kinds, known = "step", self.step_names
            elif prefix == "SITUATIONS":
                kinds, known = "situation", self.situation_names
            elif prefix in ("FUZZY", ""):
                kinds = "fuzzy" if prefix else "observation"
                known = {n for n, k in self.obs_kinds.items() if k == kinds}
            else:
                self.error(
                    ipath,
                    f"unknown instance kind {prefix + '::'!r}; expected an "
                    "observation name, STEPS::, SITUATIONS:: or FUZZY::",
                )
                out[inst] = ("invalid", target)
                continue
            if target not in known:
                what = {
                    "step": "step",
                    "situation": "situation",
                    "fuzzy": "FUZZY observation",
                    "observation": "observation",
                }[kinds]
                self.error(ipath, f"unknown {what} {target!r}{C.suggest(target, known)}")
                out[inst] = ("invalid", target)
                continue
            out[inst] = (kinds, target)
        return out

    def _scope(self, instances: dict, prev: bool, step: str | None = None) -> C.Scope:
        return C.Scope(
            "constraint",
            instances=instances,
            prev_intervals=prev,
            observations=self.obs_props,
            trajectory_step=step,
        )

    def _elements(self, doc, section: str, kind: str) -> dict[str, Element]:
        table = self.expect(doc, section, (dict,), (), default={})
        out = {}
        for name, spec in table.items():
            path = (section, name)
            if not isinstance(spec, dict):
                self.error(path, f"a {kind} is a table")
                continue
            self.unknown_keys(spec, ("instances", "start", "general", "end", "description"), path)
            scope = self._scope(self._instances(spec, path), prev=True)
            parts = {}
            for key in ("start", "general", "end"):
                parts[key] = (
                    self.check(spec[key], path + (key,), scope, ir.BOOL) if key in spec else None
                )
            out[name] = Element(kind, name, parts["start"], parts["general"], parts["end"])
        return out

    def _solutions(self, doc, action_names: list[str]) -> list[Solution]:
        table = self.expect(doc, "solutions", (list,), (), default=[])
        out, seen = [], set()
        for i, spec in enumerate(table):
            path = ("solutions", i)
            if not isinstance(spec, dict):
                self.error(path, "a solution is a table ([[solutions]])")
                continue
            self.unknown_keys(
                spec,
                (
                    "situation",
                    "step",
                    "instances",
                    "conditions",
                    "corrections",
                    "shaping",
                    "gamma",
                    "description",
                ),
                path,
            )
            sit = self.expect(spec, "situation", (str,), path, required=True)
            step = self.expect(spec, "step", (str,), path, required=True)
            if sit is not None and sit not in self.situation_names:
                self.error(
                    path + ("situation",),
                    f"unknown situation {sit!r}{C.suggest(sit, self.situation_names)}",
                )
            if step is not None and step not in self.step_names:
                self.error(
                    path + ("step",),
                    f"step {step!r} is used in a solution but not defined"
                    f"{C.suggest(step, self.step_names)}",
                )
            if (sit, step) in seen:
                self.error(path, f"solution {sit}/{step} is defined twice")
            seen.add((sit, step))
            instances = self._instances(spec, path)
            conds = self.expect(spec, "conditions", (list,), path, default=[])
            corrs = self.expect(spec, "corrections", (list,), path, default=[])
            conditions = [
                self._condition(c, path + ("conditions", j), instances, step)
                for j, c in enumerate(conds)
            ]
            corrections = [
                self._correction(c, path + ("corrections", j), instances, action_names, step)
                for j, c in enumerate(corrs)
            ]
            conditions = [c for c in conditions if c is not None]
            corrections = [c for c in corrections if c is not None]
            shaping = self._shaping(spec, path, self._scope(instances, prev=False, step=step))
            out.append(Solution(sit or "?", step or "?", conditions, corrections, shaping))
        return out

    def _gamma(self, table: dict, path: KeyPath) -> float | None:
        """A table's `gamma`: the discount its shaping assumes (the agent's), in (0, 1]; one
        model has one, wherever it is written."""
        if "gamma" not in table:
            return None
        value = table["gamma"]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not (math.isfinite(value) and 0 < value <= 1)
        ):
            self.error(
                path + ("gamma",),
                f"gamma is the agent's discount, a number in (0, 1], got {value!r}",
            )
            return None
        value = float(value)
        for other, where in self.gammas:
            if other != value:
                self.error(
                    path + ("gamma",),
                    f"gamma {value!r} differs from the {other!r} of {format_path(where)}: a "
                    "model has one discount, the agent's",
                )
                return None
        self.gammas.append((value, path + ("gamma",)))
        return value

    def _shaping(self, table: dict, path: KeyPath, scope: C.Scope) -> Shaping | None:
        """A table's `shaping`: a potential over its instances' properties, with its gamma
        (a solution's own, or the model's)."""
        model = path == ("model",)
        if "shaping" not in table:
            if "gamma" in table and not model:
                self.error(path + ("gamma",), "gamma belongs with a shaping potential")
            return None
        gamma = None if model else self._gamma(table, path)
        text = table["shaping"]
        if not isinstance(text, str):
            got = _TYPE_NAMES.get(type(text), type(text).__name__)
            self.error(
                path + ("shaping",),
                "shaping is a potential: an expression string over the instances' "
                f"properties, got a {got}",
            )
            return None
        node = self.check(text, path + ("shaping",), scope, ir.NUM, "a potential")
        gamma = gamma if gamma is not None else self.model_gamma
        if gamma is None:
            if "gamma" not in table and "gamma" not in self.model_table:
                self.error(
                    path + ("shaping",),
                    "shaping needs the discount it assumes, the agent's: gamma = 0.99 (for "
                    "example) beside it or in [model]",
                )
            return None
        return None if node is None else Shaping(node, gamma)

    def _feedback_value(self, spec, key, path, scope: C.Scope):
        """A reward or penalty: a number, or an expression over the instances' properties
        (graded feedback; a constant expression is its number)."""
        if isinstance(spec.get(key), str):
            node = self.check(spec[key], path + (key,), scope, ir.NUM, f"a {key}")
            return node.value if isinstance(node, ir.Const) else node
        value = spec.get(key)
        if key in spec and (isinstance(value, bool) or not isinstance(value, (int, float))):
            got = _TYPE_NAMES.get(type(value), type(value).__name__)
            self.error(
                path + (key,),
                f"{key!r} must be a number or an expression (a string), got a {got}",
            )
            return None
        return self._number(spec, key, path)

    def _number(self, spec, key, path):
        value = self.expect(spec, key, (int, float), path)
        if value is not None and not math.isfinite(value):
            self.error(path + (key,), f"{key} must be a finite number")
            return None
        return None if value is None else float(value)

    def _condition(self, spec, path: KeyPath, base: dict, step=None) -> Condition | None:
        if not isinstance(spec, dict):
            self.error(path, "a condition is a table ([[solutions.conditions]])")
            return None
        self.unknown_keys(
            spec,
            (
                "name",
                "constraint",
                "reward",
                "penalty",
                "mode",
                "terminate",
                "instances",
                "description",
            ),
            path,
        )
        name = self.expect(spec, "name", (str,), path, default=f"condition {path[-1] + 1}")
        scope = self._scope(self._instances(spec, path, base), prev=False, step=step)
        node = None
        if "constraint" not in spec:
            self.error(path, "missing required key 'constraint'")
        else:
            node = self.check(spec["constraint"], path + ("constraint",), scope, ir.BOOL)
        reward = self._feedback_value(spec, "reward", path, scope)
        penalty = self._feedback_value(spec, "penalty", path, scope)
        if reward is None and penalty is None and "reward" not in spec and "penalty" not in spec:
            self.error(path, "a condition needs a reward, a penalty or both")
        mode = self.expect(spec, "mode", (str,), path, default="every")
        if mode not in MODES:
            self.error(path + ("mode",), f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        terminate = self.expect(spec, "terminate", (str,), path)
        if terminate is not None and terminate not in TERMINATES:
            self.error(
                path + ("terminate",),
                f"terminate must be 'success' or 'failure', got {terminate!r}",
            )
        if node is None:
            return None
        return Condition(name, node, reward, penalty, mode, terminate)

    def _correction(
        self, spec, path: KeyPath, base: dict, action_names, step=None
    ) -> Correction | None:
        if not isinstance(spec, dict):
            self.error(path, "a correction is a table ([[solutions.corrections]])")
            return None
        self.unknown_keys(
            spec, ("name", "when", "for", "hint", "magnitude", "instances", "description"), path
        )
        name = self.expect(spec, "name", (str,), path, default=f"correction {path[-1] + 1}")
        scope = self._scope(self._instances(spec, path, base), prev=False, step=step)
        when = None
        if "when" not in spec:
            self.error(path, "missing required key 'when'")
        else:
            when = self.check(spec["when"], path + ("when",), scope, ir.BOOL)
        for_ticks = self.expect(spec, "for", (int,), path, default=1)
        if isinstance(for_ticks, int) and for_ticks < 1:
            self.error(path + ("for",), "for must be >= 1 tick")
        hint, magnitude = {}, {}
        for key, target in (("hint", hint), ("magnitude", magnitude)):
            table = self.expect(spec, key, (dict,), path, required=key == "hint", default={})
            for comp, value in table.items():
                cpath = path + (key, comp)
                if comp not in action_names:
                    self.error(
                        cpath,
                        f"unknown action component {comp!r}"
                        f"{C.suggest(comp, action_names)}; actions: "
                        f"{', '.join(action_names)}",
                    )
                    continue
                if key == "hint" and (isinstance(value, bool) or value not in (-1, 0, 1)):
                    self.error(cpath, f"a hint is -1, 0 or +1, got {value!r}")
                    continue
                if key == "magnitude" and (
                    isinstance(value, bool)
                    or not isinstance(value, int | float)
                    or not (value >= 0 and math.isfinite(value))
                ):  # (0 is a correction to 0: the feedback's `corrected` tells it from none)
                    self.error(cpath, f"a magnitude is a finite number >= 0, got {value!r}")
                    continue
                target[action_names.index(comp)] = value
        if when is None:
            return None
        return Correction(
            name,
            when,
            for_ticks if isinstance(for_ticks, int) else 1,
            {k: int(v) for k, v in hint.items() if v != 0},
            {k: float(v) for k, v in magnitude.items()},
        )
