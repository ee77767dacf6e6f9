"""cep-supervisor: an automated supervisor that watches RL agents' state streams, recognises
the steps and situations of a procedural task written as constraints in a model file, and
answers every sample with a reward or penalty and corrective hints (docs/language.md).

The core (check, replay, serve) needs nothing beyond the package's own dependencies; the other
commands name the extra they need when it is missing (`pip install 'cep-supervisor[sim]'`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter, defaultdict
from importlib import resources
from importlib.util import find_spec
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .lang import ModelError, builtin_models, load_model
from .service.replay import ReplaySetupError, mcap_state_count, print_error, replay
from .service.transport import ZenohOptions

#: What each extra brings, by the module a command imports (pyproject.toml's extras).
EXTRAS = {
    "sim": ("mujoco", "gymnasium"),
    "robot": ("can",),
    "viz": ("rerun",),
    "train": ("torch",),
    "secure": ("cryptography",),
}


def require(command: str, *extras: str) -> None:
    """Exit with a message naming the extras to install, if a module of one is missing."""
    missing = [x for x in extras if any(find_spec(m) is None for m in EXTRAS[x])]
    if missing:
        wanted = ",".join(missing)
        hint = ""
        if "train" in missing:
            hint = " (on a CPU-only machine first: pip install torch==2.13.0)"
        print(
            f"error: `cep-supervisor {command}` needs the {wanted} extra: "
            f"pip install 'cep-supervisor[{wanted}]'{hint}",
            file=sys.stderr,
        )
        raise SystemExit(2)


def _load(name: str):
    try:
        return load_model(name)
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        raise SystemExit(1) from None
    except (FileNotFoundError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_check(args) -> int:
    model = _load(args.model)
    console = Console()
    summary = model.summary()
    console.print(
        f"[bold]{model.name}[/bold] ({model.source}) compiles: "
        + ", ".join(f"{v} {k}" for k, v in summary.items())
    )
    for warning in model.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    console.print(f"executor: {_executor_line(model, args.compile)}")
    if args.verbose:
        for sol in model.solutions:
            console.print(f"  {sol.name}: " + ", ".join(c.name for c in sol.conditions))
    return 0


def _executor_line(model, compile_now: bool) -> str:
    """Which executor runs the model, and why (compiling it now with `compile_now`)."""
    from .engine import Supervisor, build_plan
    from .engine.compiled.executor import kernel_status

    backend = os.environ.get("CEP_SUPERVISOR_BACKEND", "auto")
    if backend == "numpy":
        return "numpy (asked for)"
    plan = build_plan(model)
    ok, reason = kernel_status(plan, dict(model.fields or {}))
    if not ok:
        return f"numpy: the compiled executor cannot take it: {reason}"
    if not compile_now or "first tick" in reason:
        return f"compiled; {reason}"
    with Console(stderr=True).status("compiling the model (cached after the first time)"):
        sup = Supervisor(model, backend="compiled")
    return f"compiled; {sup.backend_reason}"


def cmd_models(args) -> int:
    for name in builtin_models():
        print(name)
    return 0


def progress_bar(label: str, unit: str, console: Console, show: bool, transient=False):
    """The commands' one progress bar: label, bar, done/total units, a note, elapsed time.
    Tasks carry a `note` field (what the run has found so far, e.g. a success rate)."""
    return Progress(
        TextColumn(label),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} " + unit),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(),
        console=console,
        disable=not show,
        transient=transient,
    )


def _line_count(path: Path) -> int | None:
    try:
        with open(path, "rb") as fh:
            return sum(1 for line in fh if line.strip())
    except OSError:
        return None


#: `replay`'s exit statuses (docs/protocol.md, "Replay"): every input accepted, some rejected,
#: a recording damaged (what was readable replayed, what was skipped said on stderr)
REPLAYED, REJECTED, DAMAGED = 0, 3, 4


def _recorded_model(source: Path, trust: bool):
    """The model a daemon recording was judged by (its MCAP metadata), or None. The
    recording is untrusted: a Python observer it names is refused unless `trust`."""
    from .lang import compile_model
    from .service.recording import MODEL_METADATA, read_metadata

    recorded = read_metadata(source).get(MODEL_METADATA)
    if not recorded or not recorded.get("text"):
        return None
    try:
        return compile_model(
            recorded["text"], source=f"{source} (recorded model)", allow_observers=trust
        )
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        if not trust and any(d.refused_observer for d in exc.diagnostics):
            print(
                "error: a recording runs no code of its own: give the model with --model, or "
                "--trust-observers if you trust where the recording comes from",
                file=sys.stderr,
            )
            raise SystemExit(2) from None
        raise SystemExit(1) from None


def cmd_replay(args) -> int:
    from .service.recording import RecordingError

    source = Path(args.input)
    if not source.exists():
        print(f"error: no such file {source}", file=sys.stderr)
        return 2
    if source.suffix.lower() not in (".jsonl", ".ndjson", ".json", ".mcap"):
        print(
            f"error: {source}: replay reads MCAP recordings (.mcap) and JSON Lines (.jsonl)",
            file=sys.stderr,
        )
        return 2
    if args.rrd:
        require("replay --rrd", "viz")
    try:
        return _replay(args, source)
    except RecordingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _replay(args, source: Path) -> int:
    trusted = True
    if args.model is not None:
        model = _load(args.model)
    else:
        trusted = args.trust_observers
        model = _recorded_model(source, trusted) if source.suffix.lower() == ".mcap" else None
        if model is None:
            print(
                f"error: {source} does not say which model judged it: give --model",
                file=sys.stderr,
            )
            return 2
    out = open(args.out, "w", encoding="utf-8") if args.out else None
    events = open(args.events, "w", encoding="utf-8") if args.events else None
    show = sys.stderr.isatty() and not args.quiet
    total = None
    if show:
        is_mcap = source.suffix.lower() == ".mcap"
        total = mcap_state_count(source) if is_mcap else _line_count(source)
    try:
        with progress_bar("replay", "samples", Console(stderr=True), show, transient=True) as bar:
            task = bar.add_task("replay", total=total, note="")
            stats = replay(
                model,
                source,
                out,
                events_out=events,
                realtime=args.realtime,
                on_error=None if args.quiet else print_error,
                progress=lambda n: bar.update(task, completed=n) if n % 256 == 0 else None,
                rrd=Path(args.rrd) if args.rrd else None,
                prefix=args.prefix,
                view=args.view,
                trust_model=trusted,
            )
    except ReplaySetupError as exc:  # e.g. a recorded model's view that is not installed
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        for fh in (out, events):
            if fh is not None:
                fh.close()
    rate = stats.samples / stats.seconds if stats.seconds > 0 else float("inf")
    what = "lines" if source.suffix.lower() != ".mcap" else "state messages"
    print(
        f"{stats.lines} {what} ({stats.samples} states): {stats.feedback} answered, "
        f"{stats.rejected} rejected, {stats.gaps} seq gaps; {rate:,.0f} states/s",
        file=sys.stderr,
    )
    if args.rrd:
        print(f"Rerun recording: {args.rrd} (open it with: rerun {args.rrd})", file=sys.stderr)
    if stats.damage:
        print(f"warning: {source} is damaged: {stats.damage.summary()}", file=sys.stderr)
        if not args.quiet:
            for problem in stats.damage.problems:
                print(f"  {problem}", file=sys.stderr)
        print(
            f"  (all {stats.lines} readable messages of it were replayed; "
            f"`cep-supervisor recover {source} FIXED.mcap` writes them to a sound file)",
            file=sys.stderr,
        )
        return DAMAGED
    return REPLAYED if stats.rejected == 0 else REJECTED


def cmd_recover(args) -> int:
    """Copy every readable message of a recording cut short or damaged to a sound one."""
    from .service.recording import RecordingError, recover

    try:
        written, damage = recover(args.input, args.output)
    except RecordingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.output}: {written} messages recovered from {args.input}; {damage.summary()}")
    for problem in damage.problems:
        print(f"  {problem}")
    return 0


def cmd_deploy(args) -> int:
    """Certificates and Zenoh configs for a secure test deployment (docs/deployment.md)."""
    require("deploy", "secure")
    from .service.secure import CertificateAuthority, make_deployment, parse_agent

    if (args.ca is None) != (args.ca_key is None):
        print("error: --ca and --ca-key go together (the authority's certificate and key)",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        agents = [parse_agent(a) for a in args.agent] or [parse_agent("agent1")]
        ca = None if args.ca is None else CertificateAuthority.load(args.ca, args.ca_key)
        dep = make_deployment(
            args.folder, agents, args.host, port=args.port, prefix=args.prefix, days=args.days,
            ca=ca, ca_key_path=args.ca_key,
        )  # fmt: skip
    except (ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"the supervisor listens on {dep.endpoint}:")
    print(f"  cep-supervisor serve --model MODEL --zenoh-config {dep.supervisor_config}")
    for name, path in dep.agent_configs.items():
        spec = next(a for a in agents if a.name == name)
        share = f"environments {','.join(spec.envs)}" + (
            f", batch groups {','.join(spec.groups)}" if spec.groups else ", no batch groups"
        )
        print(f"agent {name} ({share}): --zenoh-config {path}")
    print(f"a further supervisor session: --zenoh-config {dep.supervisor_connect_config}")
    if ca is not None:
        kept = [n for n in [dep.supervisor.name, *dep.agents] if n not in dep.issued]
        print(f"issued: {', '.join(dep.issued) or 'none'}; kept as they were: "
              f"{', '.join(kept) or 'none'} (restart the supervisor: it reads the access "
              "control when it starts)")  # fmt: skip
    print(f"keep {dep.ca_key} off the deployment: whoever holds it can make identities")
    return 0


def example_streams() -> list[Path]:
    folder = resources.files("cep_supervisor").joinpath("models", "examples")
    return sorted(Path(str(p)) for p in folder.iterdir() if p.name.endswith(".jsonl"))


def cmd_demo(args) -> int:
    """The main job, on the embedded default: a supervisor daemon on a loopback Zenoh peer, the
    MuJoCo simulation with the scripted expert as its agent for a few episodes of every
    scenario, an MCAP recording and a Rerun timeline, and a summary of what was judged."""
    require("demo", "sim", "viz")
    from .adapters.sim.agent import local_daemon, run_through_daemon
    from .adapters.sim.worker import SCENARIOS
    from .service.recording import decoded

    model = _load(args.model)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    mcap, rrd = folder / "demo.mcap", folder / "demo.rrd"
    for path in (mcap, rrd):
        path.unlink(missing_ok=True)
    results = {}
    with progress_bar(
        "[bold]{task.description}", "scenarios", Console(stderr=True), sys.stderr.isatty()
    ) as bar:
        job = bar.add_task("demo", total=len(SCENARIOS), note="")
        with local_daemon(model, record=mcap, rerun=rrd) as (daemon, client):
            for name in SCENARIOS:
                bar.update(job, description=name)
                results[name] = run_through_daemon(
                    client, model, name, args.episodes, env_prefix=f"{name}-", seed=args.seed
                )
                bar.advance(job)
            counters = dict(daemon.counters)
    seen: dict[int, list[str]] = defaultdict(list)  # scenario -> situations, in order
    for _, ev in decoded(mcap, "events"):
        k = list(results).index(str(ev["env"]).rsplit("-", 1)[0])  # env "<scenario>-<row>"
        if ev["kind"] == "start" and ev["element"] == "situation" and ev["name"] not in seen[k]:
            seen[k].append(ev["name"])
    console = Console(width=None if sys.stdout.isatty() else 150)
    table = Table(
        title=f"{model.name}: the daemon judging the simulated expert, "
        f"{args.episodes} episodes per scenario"
    )
    numeric = ("mean return", "mean episode length (ticks)")
    for col in ("scenario", "verdicts", "situations seen", "ended by", *numeric):
        table.add_column(col, justify="right" if col in numeric else "left")
    for k, (name, summary) in enumerate(results.items()):
        verdicts = Counter(e.verdict for e in summary.episodes)
        ended = Counter(c for e in summary.episodes for c in set(e.ended_by))
        table.add_row(
            name,
            ", ".join(f"{v} {n}" for n, v in verdicts.most_common()),
            "\n".join(seen[k]),
            "\n".join(f"{c} x{v}" for c, v in ended.most_common()),
            f"{np.mean([e.ret for e in summary.episodes]):+.1f}",
            f"{np.mean([e.length for e in summary.episodes]):.0f}",
        )
    console.print(table)
    rejected = sum(v for key, v in counters.items() if key.startswith("rejected:"))
    console.print(
        f"daemon: {counters.get('samples_in', 0)} samples in, "
        f"{counters.get('feedback_out', 0)} feedback out, {rejected} rejected"
    )
    console.print(f"recording: {mcap} ({mcap.stat().st_size / 1024:.0f} KiB), timeline: {rrd}")
    console.print(f"see it: rerun {rrd}   replay it: cep-supervisor replay {mcap} --out fb.jsonl")
    return 0


def _at_least_one(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


_at_least_one.__name__ = "int"  # what argparse names in "invalid int value: 'abc'"


def _non_negative_int(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


_non_negative_int.__name__ = "int"


def _seconds(text: str) -> float:
    """An argparse type: a finite number of seconds >= 0."""
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be finite seconds, 0 or more, got {text}")
    return value


_seconds.__name__ = "float"


def cmd_serve(args) -> int:
    """Run the supervisor daemon until SIGINT/SIGTERM."""
    import zenoh

    from .service import protocol as P
    from .service.daemon import Daemon, DaemonOptions
    from .service.logs import log_json

    log_json(args.log_level)
    if args.rerun or args.rerun_url:
        require("serve --rerun", "viz")
    model = _load(args.model)
    options = DaemonOptions(
        prefix=args.prefix,
        envs=args.envs,
        groups=args.groups,
        record=args.record,
        rerun=args.rerun,
        rerun_url=args.rerun_url,
        view=args.view,
        events=args.events,
        supervisor_id=args.id,
        limits=P.Limits(max_message_bytes=args.max_message_bytes),
        max_queue=args.max_queue,
        max_queue_bytes=args.max_queue_bytes,
        max_envs=args.max_envs or None,
        env_idle_timeout=args.env_idle_timeout or None,
        stop_timeout=args.stop_timeout,
        record_flush=args.record_flush,
    )
    try:
        daemon = Daemon(model, ZenohOptions.from_args(args), options)
        unanswered = daemon.serve_forever()
    except (zenoh.ZError, ValueError) as exc:  # e.g. the endpoint is taken, a bad config
        print(f"error: cannot start the Zenoh session: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file it writes (--record, --rerun) or reads (--zenoh-config)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if unanswered:
        print(f"error: stopped with {unanswered} inputs not answered", file=sys.stderr)
        return 3
    return 0


def cmd_sim(args) -> int:
    """Run the MuJoCo simulation with a reference controller and count the verdicts."""
    require("sim", "sim", *(("robot",) if args.link else ()))
    from .adapters.camera_skeleton.relay import ZenohSkeleton
    from .adapters.sim.agent import run_episodes
    from .adapters.sim.env import HriDisassemblyVectorEnv
    from .adapters.sim.task import TaskConfig
    from .adapters.sim.worker import SCENARIOS

    if args.scenario is not None and args.scenario not in SCENARIOS:
        print(
            f"error: no scenario {args.scenario!r}; one of {', '.join(SCENARIOS)}", file=sys.stderr
        )
        return 2
    model = _load(args.model)
    console = Console(stderr=True)
    supervisor = _zenoh_supervisor(args, group=args.batch_group)
    config = TaskConfig(skeleton=_fault_config(args), self_filter=_self_filter(args))
    physics = None
    if args.link:
        if args.envs != 1:
            print("error: --link drives one robot: use --envs 1", file=sys.stderr)
            return 2
        physics = _linked_robot(args)
    feed = None
    if args.skeleton == "zenoh":
        feed = ZenohSkeleton.connect(
            args.skeleton_connect, env_base=args.env_base, prefix=args.prefix, timeout=args.timeout
        )
    env = HriDisassemblyVectorEnv(
        args.envs,
        model=model,
        supervisor=supervisor,
        corrective=args.corrective,
        scenario=args.scenario,
        config=config,
        skeleton_feed=feed,
        physics=physics,
    )
    wins = 0
    with progress_bar("[bold]{task.description}", "episodes", console, not args.quiet) as bar:
        job = bar.add_task(f"{args.policy} policy", total=args.episodes, note="")

        def finished(result) -> None:
            nonlocal wins
            wins += result.verdict == "success"
            done = bar.tasks[job].completed + 1
            bar.update(job, advance=1, note=f"success {wins / done:.1%}")

        try:
            summary = run_episodes(env, args.policy, args.episodes, args.seed, finished)
        finally:
            env.close()
    table = Table(
        title=f"{args.policy} policy, {args.episodes} episodes: the supervisor's verdicts"
    )
    for col in ("scenario", "episodes", "success", "failure", "no verdict", "mean return",
                "mean episode length (ticks)"):  # fmt: skip
        table.add_column(col, justify="left" if col == "scenario" else "right", no_wrap=True)
    for name, eps in summary.by_scenario().items():
        table.add_row(
            name,
            str(len(eps)),
            str(sum(e.verdict == "success" for e in eps)),
            str(sum(e.verdict == "failure" for e in eps)),
            str(sum(e.verdict == "truncated" for e in eps)),
            f"{np.mean([e.ret for e in eps]):+.1f}",
            f"{np.mean([e.length for e in eps]):.0f}",
        )
    out = Console(width=None if sys.stdout.isatty() else 132)
    out.print(table)
    out.print(f"success rate: {summary.rate():.1%} ({args.policy} policy)")
    return 0


def _linked_robot(args):
    """The simulated LBR iiwa on one end of a CAN bus, and the simulation's physics on the
    other (the deployment path: policy -> link -> robot), stepped lock-step."""
    from .adapters.iiwa_fri.link import LinkedPhysics, RobotLink, open_bus
    from .adapters.iiwa_fri.robot import SimulatedRobot

    robot_bus = open_bus(args.can_interface, args.can_channel)
    controller_bus = open_bus(args.can_interface, args.can_channel)
    robot = SimulatedRobot(robot_bus)
    return LinkedPhysics(
        RobotLink(controller_bus),
        reset_robot=robot.reset,
        pump=robot.step,
        owns=(robot_bus, controller_bus),
        config=robot.physics.config,  # the same limits on both ends
    )


def _add_fault_arguments(parser) -> None:
    g = parser.add_argument_group("skeleton-tracker faults")
    g.add_argument("--noise", type=float, default=0.02, help="m per axis (default 0.02)")
    g.add_argument("--camera-hz", type=float, help="camera rate (default: every control tick)")
    g.add_argument("--latency", type=int, default=0, help="frames of latency")
    g.add_argument("--drop", type=float, default=0.0, help="probability a frame is lost")
    g.add_argument("--low-confidence", type=float, default=0.0, help="per keypoint probability")
    g.add_argument("--misidentify", type=float, default=0.0, help="per frame probability")
    g.add_argument(
        "--phantom", type=float, default=0.0, help="per frame probability: robot taken for a person"
    )
    g.add_argument(
        "--swap", type=float, default=0.0, help="per frame probability: worker/phantom swaps"
    )
    g.add_argument(
        "--no-self-filter",
        action="store_true",
        help="pass on keypoints on the robot's links as the worker (the self-filter is on)",
    )


def _fault_config(args):
    from .adapters.camera_skeleton.feed import FaultConfig

    try:
        return FaultConfig(
            noise=args.noise,
            camera_hz=args.camera_hz,
            latency=args.latency,
            drop=args.drop,
            low_confidence=args.low_confidence,
            misidentify=args.misidentify,
            phantom=args.phantom,
            swap=args.swap,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def _self_filter(args):
    """The skeleton feed's robot self-filter (docs/skeleton.md), or None with --no-self-filter."""
    from .adapters.camera_skeleton.selffilter import FilterConfig

    return None if args.no_self_filter else FilterConfig()


def cmd_skeleton(args) -> int:
    """The skeleton feed over Zenoh: relay the simulation's ground truth through the tracker's
    faults, or send a recorded keypoint file."""
    import signal
    import threading

    import zenoh

    from .adapters.camera_skeleton.recorded import RecordingError
    from .adapters.camera_skeleton.relay import (
        DEFAULT_SKELETON_LISTEN,
        SkeletonRelay,
        publish_recording,
    )
    from .service.transport import make_config

    config = _fault_config(args)
    options = ZenohOptions.from_args(args)
    if not (options.listen or options.connect or options.config_file):
        options.listen = [DEFAULT_SKELETON_LISTEN]
    try:
        session = zenoh.open(make_config(options))
    except zenoh.ZError as exc:
        print(f"error: cannot start the Zenoh session: {exc}", file=sys.stderr)
        return 2
    try:
        if args.recording:
            try:
                sent = publish_recording(
                    session,
                    args.recording,
                    args.env,
                    config,
                    prefix=args.prefix,
                    fps=args.fps,
                    seed=args.seed,
                    realtime=not args.fast,
                    loops=args.loops,
                )
            except (RecordingError, OSError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            print(f"sent {sent} frames to {args.prefix}/{args.env}/skeleton")
            return 0
        relay = SkeletonRelay(
            session, config, prefix=args.prefix, seed=args.seed, self_filter=_self_filter(args)
        )
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        print(
            f"relaying {args.prefix}/*/skeleton/truth -> {args.prefix}/<env>/skeleton", flush=True
        )
        stop.wait()
        relay.close()
        print(json.dumps(relay.counters))
        return 0
    finally:
        session.close()


def _zenoh_supervisor(args, group: str | None = None):
    """With `--supervisor zenoh`, a daemon over Zenoh as the environments' judge (else None);
    an error exit when none answers."""
    if args.supervisor != "zenoh":
        return None
    from .adapters.sim.supervision import ZenohSupervisor
    from .service.client import SupervisorClient, SupervisorTimeout
    from .service.transport import DEFAULT_LISTEN

    options = ZenohOptions.from_args(args)
    if not options.connect and not options.config_file:
        options.connect = [DEFAULT_LISTEN]
    client = SupervisorClient(options=options, prefix=getattr(args, "prefix", "cep"))
    try:
        found = client.wait_for_supervisor(timeout=args.timeout)
    except SupervisorTimeout as exc:
        client.close()
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    Console(stderr=True).print(f"supervisor {', '.join(found)} over Zenoh")
    return ZenohSupervisor(client, env_base=args.env_base, group=group, timeout=args.timeout)


def _own_task(args, kept=None) -> dict:
    """A user's own task (--env, --model, --fields, --reward) as `train.Run` fields, checked
    against its model before anything is trained: an error exit that says what and where.
    `kept`: a checkpoint's Run, whose task the options not given keep."""
    from .policies.environments import environments_of
    from .policies.train import Run

    def absolute(ref):  # a file the checkpoint should find again from another directory
        if ref and Path(ref).is_file():
            return str(Path(ref).resolve())
        return ref

    fields = getattr(args, "fields", None)
    if fields and ":" in fields:
        module, _, name = fields.rpartition(":")
        fields = f"{absolute(module)}:{name}"
    own = {
        "env": args.env,
        "model": absolute(args.model),
        "fields": fields,
        "reward": getattr(args, "reward", None),
    }
    base = kept if kept is not None else Run()
    own = {k: getattr(base, k) if v is None else v for k, v in own.items()}
    if own["env"] is not None and getattr(args, "supervisor", "in-process") != "in-process":
        raise SystemExit(
            "error: --supervisor zenoh judges the HRI simulation; a Gymnasium environment "
            "(--env) is judged by the engine in this process"
        )
    try:
        environments_of(Run(**own)).check()
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        raise SystemExit(1) from None
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None
    return own


PROGRESS_LINE_S = 30.0  # without a terminal, `train` prints where it stands this often


def _progress_line(status) -> str:
    """Where a training run stands, as one line of a log."""
    train = "-" if status.train_success is None else f"{status.train_success:.0%}"
    evaluated = "-" if status.eval_success is None else f"{status.eval_success:.0%}"
    return (
        f"step {status.step}/{status.steps} ({status.step / status.steps:.0%}), "
        f"{status.steps_per_second:.0f} steps/s, {status.episodes} episodes; success: last "
        f"{len(status.recent)} training episodes {train}, last evaluation {evaluated}"
    )


def cmd_train(args) -> int:
    """Train an agent with the supervisor's feedback; a progress bar, a learning curve (CSV),
    checkpoints (best.pt, last.pt) in --out."""
    require("train", "train", "sim")
    from .policies.train import Run, agent_config, parse_overrides, train

    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    run = Run(
        agent=args.agent,
        feedback=args.feedback,
        steps=args.steps,
        seed=args.seed,
        envs=args.envs,
        preset=args.preset,
        out=args.out or f"runs/{args.agent}-{args.feedback}-{args.seed}",
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        action_range=args.action_range,
        overrides=overrides,
        eval_seeds=args.eval_seeds,
        **_own_task(args),
    )
    try:
        agent_config(run)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    console = Console(stderr=True)
    bar_shown = console.is_terminal and not args.quiet
    lines_shown = not console.is_terminal and not args.quiet  # a log: a line now and then
    with progress_bar(f"[bold]{run.agent} {run.feedback}", "steps", console, bar_shown) as bar:
        job = bar.add_task("train", total=run.steps, note="")
        next_line = time.monotonic() + PROGRESS_LINE_S

        def progress(status, row):
            nonlocal next_line
            if row is not None:
                last = f"eval success {row['eval_success']:.0%}, train {row['train_success']:.0%}"
                bar.update(job, completed=status.step, note=last)
                if not args.quiet:
                    console.print(
                        f"step {status.step}: eval success {row['eval_success']:.1%} "
                        f"(return {row['eval_return']:+.1f}), train success "
                        f"{row['train_success']:.1%}, {row['sps']:.0f} steps/s",
                        soft_wrap=True,
                    )
            elif bar_shown:
                bar.update(job, completed=status.step)
            elif lines_shown and time.monotonic() >= next_line:
                next_line = time.monotonic() + PROGRESS_LINE_S
                console.print(_progress_line(status), highlight=False, soft_wrap=True)

        result = train(run, supervisor=_zenoh_supervisor(args), progress=progress)
    best = result["best_success"]
    print(
        f"{run.agent} {run.feedback}, {result['steps']} steps ({result['episodes']} training "
        f"episodes): the deterministic policy, no corrections executed, succeeded in "
        f"{result['final_success']:.1%} of {run.eval_episodes} evaluation episodes at the end"
        f" and in {best:.1%} at its best evaluation (best.pt); curve and checkpoints in {run.out}"
    )
    return 0


def cmd_eval(args) -> int:
    """The success rate of a checkpoint's deterministic policy (no corrections executed)."""
    require("eval", "train", "sim")
    from dataclasses import replace

    from .policies.environments import environments_of
    from .policies.train import evaluate, load

    try:
        agent, run, scale = load(args.checkpoint)
    except OSError as exc:
        print(f"error: cannot read the checkpoint: {exc}", file=sys.stderr)
        return 2
    run = replace(run, **_own_task(args, kept=run))
    success, ret = evaluate(
        agent, scale, args.episodes, args.seed, envs=args.envs, environments=environments_of(run)
    )
    print(
        f"{args.checkpoint} ({run.agent}, {run.feedback}): success {success:.1%} over "
        f"{args.episodes} episodes, mean return {ret:+.1f}"
    )
    return 0


def _add_own_task_arguments(parser, default="") -> None:
    g = parser.add_argument_group(f"a Gymnasium environment of your own {default}".strip())
    g.add_argument("--env", help="a Gymnasium id, e.g. Reacher-v5 (default: the HRI simulation)")
    g.add_argument("--model", help="the model that judges it, a file or a built-in name "
                   "(examples/reacher)")  # fmt: skip
    g.add_argument(
        "--fields",
        metavar="MODULE:FUNCTION",
        help="where the samples' fields come from where the environment puts none in "
        "info['fields']: FUNCTION(env, obs, info), MODULE importable or a .py file",
    )


def _add_check(sub) -> None:
    """The `check` command's options."""
    p = sub.add_parser("check", help="compile a model and print its errors or a summary")
    p.add_argument("model", help="a model file, or the name of a built-in model")
    p.add_argument("-v", "--verbose", action="store_true", help="list the conditions too")
    p.add_argument(
        "--compile",
        action="store_true",
        help="compile the model for the compiled executor now (cached for later starts)",
    )
    _add_backend(p)
    p.set_defaults(func=cmd_check)


def _add_models(sub) -> None:
    """The `models` command's options."""
    p = sub.add_parser("models", help="list the built-in models")
    p.set_defaults(func=cmd_models)


def _add_replay(sub) -> None:
    """The `replay` command's options."""
    p = sub.add_parser("replay", help="run a recorded stream through the engine")
    p.add_argument(
        "--model",
        help="a model file or a built-in model name (default for a daemon's MCAP recording: "
        "the model it recorded)",
    )
    p.add_argument("input", help="a recording: MCAP from the daemon, or JSON Lines of states")
    p.add_argument("--out", help="write one JSON line per feedback here")
    p.add_argument("--events", help="write the interval and observation events here (JSONL)")
    p.add_argument("--realtime", action="store_true", help="replay at the recorded pace")
    p.add_argument(
        "--prefix", default="cep", help="key-expression prefix of an MCAP recording (default cep)"
    )
    p.add_argument("--rrd", help="write a Rerun recording of what was judged here (.rrd)")
    p.add_argument(
        "--view",
        help="how the timeline draws the task's world: an installed view or module:callable "
        "(default: the model's [model] view, else its 3-D fields)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress, no per-line errors")
    p.add_argument(
        "--trust-observers",
        action="store_true",
        help="run the model a recording names with its Python observers and view (a "
        "recording is untrusted input: without this, they are refused)",
    )
    _add_backend(p)
    p.set_defaults(func=cmd_replay)


def _add_recover(sub) -> None:
    """The `recover` command's options."""
    p = sub.add_parser(
        "recover", help="copy every readable message of a damaged recording to a sound one"
    )
    p.add_argument("input", help="the MCAP recording, e.g. one cut short by a crash")
    p.add_argument("output", help="the MCAP file to write")
    p.set_defaults(func=cmd_recover)


def _add_deploy(sub) -> None:
    """The `deploy` command's options."""
    p = sub.add_parser(
        "deploy",
        help="make the certificates and Zenoh configs of a secure deployment (TLS, access control)",
    )
    p.add_argument("folder", help="where to write them (made if need be)")
    p.add_argument(
        "--agent",
        action="append",
        default=[],
        metavar="NAME[:ENVS[:GROUPS]]",
        help="an agent identity (repeatable; default agent1): NAME (every environment and "
        "batch group), NAME:0,1 (environments 0 and 1, no batch groups), NAME:*:left (every "
        "environment, batch group left)",
    )
    p.add_argument("--host", default="localhost", help="the host the agents connect to")
    p.add_argument("--port", type=int, default=7447, help="the supervisor's TLS port (7447)")
    p.add_argument("--prefix", default="cep", help="key-expression prefix (default cep)")
    p.add_argument("--days", type=int, default=365, help="how long the identities are valid")
    p.add_argument(
        "--ca",
        metavar="CA.pem",
        help="issue from this existing authority (with --ca-key) instead of a new one: the "
        "folder's identities it signed are kept, the others issued (to add or revoke agents)",
    )
    p.add_argument("--ca-key", metavar="CA-KEY.pem", help="the private key of --ca")
    p.set_defaults(func=cmd_deploy)


def _add_serve(sub) -> None:
    """The `serve` command's options."""
    p = sub.add_parser("serve", help="run the supervisor daemon over Zenoh")
    p.add_argument("--model", required=True, help="a model file or a built-in model name")
    p.add_argument("--prefix", default="cep", help="key-expression prefix (default cep)")
    p.add_argument(
        "--envs",
        default="*",
        help="the environments served: a key-expression chunk such as '*' or 'a$*' (default *)",
    )
    p.add_argument("--groups", default="*", help="the batch groups served (default *)")
    p.add_argument("--record", help="record everything that passes to this MCAP file")
    p.add_argument("--rerun", help="write the Rerun timeline of what is judged to this .rrd file")
    p.add_argument(
        "--rerun-url", help="or stream it to a running Rerun viewer (rerun+http://HOST:9876/proxy)"
    )
    p.add_argument(
        "--view",
        help="how the timeline draws the task's world: an installed view or module:callable "
        "(default: the model's [model] view, else its 3-D fields)",
    )
    p.add_argument(
        "--events",
        choices=["all", "changes", "none"],
        default="changes",
        help="events to publish: all, all but 'update' (default), none",
    )
    p.add_argument("--id", help="this supervisor's id (default: random)")
    p.add_argument(
        "--max-message-bytes",
        type=_at_least_one,
        default=16 * 1024 * 1024,
        help="the largest message taken; larger ones are too_large (default 16777216: 16 MiB)",
    )
    p.add_argument(
        "--max-queue",
        type=_at_least_one,
        default=65_536,
        help="inputs held before the daemon stops reading (back-pressure; default 65536)",
    )
    p.add_argument(
        "--max-queue-bytes",
        type=_at_least_one,
        default=256 * 1024 * 1024,
        help="bytes of inputs held before the daemon stops reading (default 268435456: 256 "
        "MiB; Zenoh's channel before the queue holds as many of the largest messages as fit)",
    )
    p.add_argument(
        "--max-envs",
        type=_non_negative_int,
        default=1 << 20,
        help="environments served at once; a new one past it is refused with too_many_envs "
        "(default 1048576; 0: no limit)",
    )
    p.add_argument(
        "--env-idle-timeout",
        type=_seconds,
        default=600.0,
        help="seconds after which an environment that sent nothing is forgotten (default "
        "600; 0: never)",
    )
    p.add_argument(
        "--stop-timeout",
        type=_seconds,
        help="seconds a stop (SIGTERM, SIGINT) may take to answer what is queued; past it, "
        "or at a second signal, the rest is left and the exit status is 3 (default: no limit)",
    )
    p.add_argument(
        "--record-flush",
        type=_seconds,
        default=1.0,
        help="seconds between the recording's flushes to the file: what a crash may lose "
        "(default 1; 0: only when a chunk is full)",
    )
    p.add_argument(
        "--log-level",
        default="info",
        choices=["debug", "info", "warning", "error"],
        help="what the daemon logs (JSON lines on stderr)",
    )
    ZenohOptions.add_arguments(p)
    _add_backend(p)
    p.set_defaults(func=cmd_serve)


def _add_sim(sub) -> None:
    """The `sim` command's options."""
    p = sub.add_parser("sim", help="run the MuJoCo simulation with the expert or a random policy")
    p.add_argument(
        "--policy",
        choices=["expert", "random"],
        default="expert",
        help="the agent: the scripted expert or uniformly random actions",
    )
    p.add_argument("--episodes", type=int, default=20, help="episodes to run (all environments)")
    p.add_argument("--envs", type=_at_least_one, default=4, help="environments stepped together")
    p.add_argument("--scenario", help="fix the scenario (e.g. switch-side); default: drawn")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' draws")
    p.add_argument("--corrective", action="store_true", help="execute the supervisor's corrections")
    p.add_argument("--model", default="hri_disassembly", help="the supervisor's model")
    p.add_argument(
        "--supervisor",
        choices=["in-process", "zenoh"],
        default="in-process",
        help="the engine in this process (default), or a daemon over Zenoh",
    )
    p.add_argument("--prefix", default="cep", help="key-expression prefix (zenoh)")
    p.add_argument("--env-base", type=int, default=0, help="wire env id of the first row (zenoh)")
    p.add_argument(
        "--batch-group", help="send each tick as one batch of this group (zenoh); default lock-step"
    )
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the daemon")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--skeleton",
        choices=["in-process", "zenoh"],
        default="in-process",
        help="the tracker: in this process with the faults below (default), or the "
        "`cep-supervisor skeleton` relay over Zenoh",
    )
    p.add_argument(
        "--skeleton-connect",
        default="tcp/127.0.0.1:7448",
        help="the relay's endpoint (default tcp/127.0.0.1:7448)",
    )
    p.add_argument(
        "--link",
        action="store_true",
        help="drive the simulated LBR iiwa through the CAN link (iiwa_fri), with its 3 N stop",
    )
    p.add_argument("--can-interface", default="virtual", help="python-can interface (virtual)")
    p.add_argument("--can-channel", default="cep-iiwa", help="python-can channel")
    _add_fault_arguments(p)
    ZenohOptions.add_arguments(p)
    _add_backend(p)
    p.set_defaults(func=cmd_sim)


def _add_skeleton(sub) -> None:
    """The `skeleton` command's options."""
    p = sub.add_parser(
        "skeleton", help="the skeleton-tracking feed over Zenoh (noise, dropouts, ...)"
    )
    p.add_argument(
        "--from",
        dest="recording",
        help="send this recorded keypoint file (JSON Lines) instead of relaying the simulation",
    )
    p.add_argument("--env", default="0", help="the environment a recording is sent to")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of a recording without t")
    p.add_argument("--fast", action="store_true", help="send a recording as fast as possible")
    p.add_argument("--loops", type=int, default=1, help="times to send a recording")
    _add_fault_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' draws")
    p.add_argument("--prefix", default="cep", help="key-expression prefix (default cep)")
    ZenohOptions.add_arguments(p)
    p.set_defaults(func=cmd_skeleton)


def _add_train(sub) -> None:
    """The `train` command's options."""
    from .policies.modes import MODES as FEEDBACK_MODES
    from .policies.presets import ACTION_RANGES, EVAL_SEEDS

    p = sub.add_parser("train", help="train SAC, DDPG or PPO with the supervisor's feedback")
    p.add_argument("--agent", choices=["sac", "ddpg", "ppo"], default="sac", help="the agent")
    p.add_argument(
        "--feedback",
        choices=FEEDBACK_MODES,
        default="corrective",
        help="what the agent learns from the supervisor (docs/policies.md)",
    )
    p.add_argument("--steps", type=int, default=50_000, help="environment steps")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' draws")
    p.add_argument("--envs", type=_at_least_one, default=4, help="environments stepped together")
    p.add_argument(
        "--preset",
        choices=["cpu", "paper"],
        default="cpu",
        help="the hyperparameters: the paper's, or smaller ones that train on a CPU",
    )
    p.add_argument(
        "--action-range",
        choices=ACTION_RANGES,
        help="what the agent's +-1 means: the action space's bounds or the controller's reach "
        "in one tick (default: the preset's; docs/policies.md)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="a hyperparameter over the preset's, e.g. --set imitation_weight=5 (repeatable; "
        "the names: docs/policies.md)",
    )
    p.add_argument("--out", help="folder for the curve and checkpoints")
    p.add_argument("--eval-every", type=int, default=5000, help="steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=40, help="episodes per evaluation")
    p.add_argument(
        "--eval-seeds",
        choices=EVAL_SEEDS,
        default="by-step",
        help="the evaluations' episodes: others at every evaluation (by-step, seeds from "
        "10,000 + step) or the same ones every time (fixed)",
    )
    p.add_argument(
        "--supervisor",
        choices=["in-process", "zenoh"],
        default="in-process",
        help="the engine in this process, or a daemon over Zenoh",
    )
    p.add_argument("--env-base", type=int, default=0, help="wire env id of the first row (zenoh)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the daemon")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_own_task_arguments(p)
    p.add_argument(
        "--reward",
        choices=["supervisor", "env"],
        help="what the agent learns from: the supervisor's feedback (default), or the "
        "environment's own reward (--env), the supervisor judging only (a baseline)",
    )
    ZenohOptions.add_arguments(p)
    _add_backend(p)
    p.set_defaults(func=cmd_train)


def _add_eval(sub) -> None:
    """The `eval` command's options."""
    p = sub.add_parser("eval", help="the success rate of a trained agent's checkpoint")
    p.add_argument("checkpoint", help="a checkpoint of `train` (best.pt or last.pt)")
    p.add_argument("--episodes", type=int, default=100, help="episodes to judge")
    p.add_argument("--seed", type=int, default=12345, help="seed of the episodes (unseen ones)")
    p.add_argument("--envs", type=_at_least_one, default=8, help="environments stepped together")
    _add_own_task_arguments(p, "(default: the checkpoint's)")
    _add_backend(p)
    p.set_defaults(func=cmd_eval)


def _add_demo(sub) -> None:
    """The `demo` command's options."""
    p = sub.add_parser(
        "demo", help="the main job: the daemon judging the simulated expert, recorded and drawn"
    )
    p.add_argument("--model", default="hri_disassembly", help=argparse.SUPPRESS)
    p.add_argument("--episodes", type=int, default=2, help="episodes per scenario (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' draws")
    p.add_argument("--out", default="cep-demo", help="folder for demo.mcap and demo.rrd")
    _add_backend(p)
    p.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cep-supervisor",
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        epilog="docs/language.md: the model language; docs/protocol.md: the wire protocol.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_parser = sub.add_parser

    def add_parser(*a, **k):  # every command's options show their defaults
        return _add_parser(*a, formatter_class=_Help, **k)

    sub.add_parser = add_parser

    for add in (
        _add_check,
        _add_models,
        _add_replay,
        _add_recover,
        _add_deploy,
        _add_serve,
        _add_sim,
        _add_skeleton,
        _add_train,
        _add_eval,
        _add_demo,
    ):
        add(sub)
    return parser


class _Help(argparse.HelpFormatter):
    """Every option's help ends with its default, unless it says it already."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default in (None, False, argparse.SUPPRESS)
            or action.option_strings == []
            or isinstance(default, list)
        ):
            return text
        return f"{text} (default: {default})"


def _add_backend(parser) -> None:
    parser.add_argument(
        "--backend",
        choices=["auto", "numpy", "compiled"],
        help="the engine's executor: compiled (numba, a native loop per model), numpy, or "
        "auto: compiled where it can be, else numpy (default: $CEP_SUPERVISOR_BACKEND, else "
        "auto)",
    )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "backend", None):  # every Supervisor the command makes takes it
        os.environ["CEP_SUPERVISOR_BACKEND"] = args.backend
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
