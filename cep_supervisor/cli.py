"""cep-supervisor: an automated supervisor that watches RL agents' state streams, recognises
the steps and situations of a procedural task written as constraints in a model file, and
answers every sample with a reward or penalty and corrective hints (docs/language.md).

The core (check, replay, serve) needs nothing beyond the package's own dependencies; the other
commands name the extra they need when it is missing (`pip install 'cep-supervisor[sim]'`).
Each command is one function below that declares its options (those the dataclasses hold come
from them: `service/options.py`) and the function that runs it; `COMMANDS` lists them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib import resources
from importlib.util import find_spec
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from .lang import ModelError, builtin_models, load_model
from .service.options import add, add_backend, add_options, at_least_one, from_args
from .service.replay import (
    ReplaySetupError,
    jsonl_state_count,
    mcap_state_count,
    print_error,
    replay,
)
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
        cpu = " (on a CPU-only machine first: pip install torch==2.13.0)"
        hint = cpu if "train" in missing else ""
        fail(f"`cep-supervisor {command}` needs the {wanted} extra: "
             f"pip install 'cep-supervisor[{wanted}]'{hint}")  # fmt: skip


class Failed(SystemExit):
    """A command that cannot do what it was asked: its message is said, `main` returns
    its status."""


def fail(message: str, status: int = 2):
    """Stop the command with `error: message` on stderr and exit status `status`."""
    print(f"error: {message}", file=sys.stderr)
    raise Failed(status)


def _load(name: str):
    try:
        return load_model(name)
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        raise SystemExit(1) from None
    except (FileNotFoundError, OSError) as exc:
        fail(str(exc))


def progress_bar(label: str, unit: str, console: Console, show: bool, transient=False):
    """The commands' one progress bar: label, bar, done/total units, a note, elapsed time.
    Tasks carry a `note` field (what the run has found so far, e.g. a success rate)."""
    return Progress(
        TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total} " + unit),
        TextColumn("{task.fields[note]}"), TimeElapsedColumn(), console=console,
        disable=not show, transient=transient,
    )  # fmt: skip


# ---------------------------------------------------------------------------------- check
def check(sub) -> None:
    p = sub.add_parser("check", help="compile a model and print its errors or a summary")
    p.add_argument("model", help="a model file, or the name of a built-in model")
    p.add_argument("-v", "--verbose", action="store_true", help="list the conditions too")
    p.add_argument("--compile", action="store_true", help="compile the model for the compiled "
                   "executor now (cached for later starts)")  # fmt: skip
    add(p, "--topics", metavar="MAP", help="check a ROS 2 topic map against it too")
    add_backend(p)
    p.set_defaults(func=run_check)


def run_check(args) -> int:
    model = _load(args.model)
    console = Console()
    summary = model.summary()
    console.print(f"[bold]{model.name}[/bold] ({model.source}) compiles: "
                  + ", ".join(f"{v} {k}" for k, v in summary.items()))  # fmt: skip
    potentials = model.potentials()
    if potentials:  # (one gamma: the loader holds them equal)
        owners = ", ".join("the model" if k is None else model.solutions[k].name
                           for k, _ in potentials)  # fmt: skip
        console.print(f"shaping: potentials of {owners}; gamma {potentials[0][1].gamma!r}")
    for warning in model.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    console.print(f"executor: {_executor_line(model, args.compile, args.backend)}")
    if args.verbose:
        for sol in model.solutions:
            console.print(f"  {sol.name}: " + ", ".join(c.name for c in sol.conditions))
    if args.topics:  # a ROS 2 topic map against the model
        from .adapters.ros2.commands import check_topics

        return check_topics(args, model)
    return 0


def _executor_line(model, compile_now: bool, backend: str | None) -> str:
    """Which executor runs the model, and why (compiling it now with `compile_now`)."""
    import os

    from .engine import Supervisor, build_plan
    from .engine.compiled.executor import kernel_status

    if (backend or os.environ.get("CEP_SUPERVISOR_BACKEND", "auto")) == "numpy":
        return "numpy (asked for)"
    ok, reason = kernel_status(build_plan(model), dict(model.fields or {}))
    if not ok:
        return f"numpy: the compiled executor cannot take it: {reason}"
    if not compile_now or "first tick" in reason:
        return f"compiled; {reason}"
    with Console(stderr=True).status("compiling the model (cached after the first time)"):
        sup = Supervisor(model, backend="compiled")
    return f"compiled; {sup.backend_reason}"


def models(sub) -> None:
    sub.add_parser("models", help="list the built-in models").set_defaults(func=run_models)


def run_models(args) -> int:
    for name in builtin_models():
        print(name)
    return 0


# --------------------------------------------------------------------------------- replay
#: `replay`'s exit statuses (docs/protocol.md, "Replay"): every input accepted, some rejected,
#: a recording damaged (what was readable replayed, what was skipped said on stderr)
REPLAYED, REJECTED, DAMAGED = 0, 3, 4


def replay_command(sub) -> None:
    p = sub.add_parser("replay", help="run a recorded stream through the engine")
    add(p, "--model", help="a model file or a built-in model name (default for a daemon's MCAP "
        "recording: the model it recorded)")  # fmt: skip
    p.add_argument("input", help="a recording: MCAP from the daemon, or JSON Lines of states")
    add(p, "--out", help="write one JSON line per feedback here")
    add(p, "--events", help="write the interval and observation events here (JSONL)")
    add(p, "--realtime", action="store_true", help="replay at the recorded pace")
    add(p, "--prefix", default="cep",
        help="key-expression prefix of an MCAP recording (default cep)")  # fmt: skip
    add(p, "--rrd", help="write a Rerun recording of what was judged here (.rrd)")
    add(p, "--view", help=VIEW_HELP)
    add(p, "-q", "--quiet", action="store_true", help="no progress, no per-line errors")
    _ros2_commands().add_replay_arguments(p)
    add(p, "--trust-observers", action="store_true",
        help="run the model a recording names with its Python observers and view (a "
        "recording is untrusted input: without this, they are refused)")  # fmt: skip
    add_backend(p)
    p.set_defaults(func=run_replay)


VIEW_HELP = ("how the timeline draws the task's world: an installed view or module:callable "
             "(default: the model's [model] view, else its 3-D fields)")  # fmt: skip


def run_replay(args) -> int:
    from .adapters.ros2.commands import cmd_replay_bag, is_bag_replay
    from .service.recording import RecordingError

    if is_bag_replay(args):  # a ROS 2 bag (--topics)
        return cmd_replay_bag(args)
    source = Path(args.input)
    if not source.exists():
        fail(f"no such file {source}")
    if source.suffix.lower() not in (".jsonl", ".ndjson", ".json", ".mcap"):
        fail(f"{source}: replay reads MCAP recordings (.mcap) and JSON Lines (.jsonl)")
    if args.rrd:
        require("replay --rrd", "viz")
    try:
        return _replay(args, source)
    except RecordingError as exc:
        fail(str(exc))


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
            fail("a recording runs no code of its own: give the model with --model, or "
                 "--trust-observers if you trust where the recording comes from")  # fmt: skip
        raise SystemExit(1) from None


def _replay(args, source: Path) -> int:
    is_mcap = source.suffix.lower() == ".mcap"
    trusted = args.model is not None or args.trust_observers
    if args.model is not None:
        model = _load(args.model)
    else:
        model = _recorded_model(source, trusted) if is_mcap else None
        if model is None:
            fail(f"{source} does not say which model judged it: give --model")
    out = open(args.out, "w", encoding="utf-8") if args.out else None
    events = open(args.events, "w", encoding="utf-8") if args.events else None
    show = sys.stderr.isatty() and not args.quiet
    total = None
    if show:
        total = mcap_state_count(source) if is_mcap else jsonl_state_count(source)
    try:
        with progress_bar("replay", "samples", Console(stderr=True), show, transient=True) as bar:
            task = bar.add_task("replay", total=total, note="")
            stats = replay(
                model, source, out, events_out=events, realtime=args.realtime,
                on_error=None if args.quiet else print_error,
                progress=lambda n: bar.update(task, completed=n) if n % 256 == 0 else None,
                rrd=Path(args.rrd) if args.rrd else None, prefix=args.prefix, view=args.view,
                backend=args.backend, trust_model=trusted,
            )  # fmt: skip
    except ReplaySetupError as exc:  # e.g. a recorded model's view that is not installed
        fail(str(exc))
    finally:
        for fh in (out, events):
            if fh is not None:
                fh.close()
    rate = stats.samples / stats.seconds if stats.seconds > 0 else float("inf")
    what = "state messages" if is_mcap else "lines"
    say = lambda text: print(text, file=sys.stderr)  # noqa: E731
    say(f"{stats.lines} {what} ({stats.samples} states): {stats.feedback} answered, "
        f"{stats.rejected} rejected, {stats.gaps} seq gaps; {rate:,.0f} states/s")  # fmt: skip
    if args.rrd:
        say(f"Rerun recording: {args.rrd} (open it with: rerun {args.rrd})")
    if stats.damage:
        say(f"warning: {source} is damaged: {stats.damage.summary()}")
        if not args.quiet:
            for problem in stats.damage.problems:
                say(f"  {problem}")
        say(f"  (all {stats.lines} readable messages of it were replayed; `cep-supervisor "
            f"recover {source} FIXED.mcap` writes them to a sound file)")  # fmt: skip
        return DAMAGED
    return REPLAYED if stats.rejected == 0 else REJECTED


def recover(sub) -> None:
    p = sub.add_parser("recover", help="copy every readable message of a damaged recording "
                       "to a sound one")  # fmt: skip
    p.add_argument("input", help="the MCAP recording, e.g. one cut short by a crash")
    p.add_argument("output", help="the MCAP file to write")
    p.set_defaults(func=run_recover)


def run_recover(args) -> int:
    """Copy every readable message of a recording cut short or damaged to a sound one."""
    from .service.recording import RecordingError, recover

    try:
        written, damage = recover(args.input, args.output)
    except (RecordingError, OSError) as exc:
        fail(str(exc))
    print(f"{args.output}: {written} messages recovered from {args.input}; {damage.summary()}")
    for problem in damage.problems:
        print(f"  {problem}")
    return 0


# --------------------------------------------------------------------------------- deploy
def deploy(sub) -> None:
    p = sub.add_parser("deploy", help="make the certificates and Zenoh configs of a secure "
                       "deployment (TLS, access control)")  # fmt: skip
    p.add_argument("folder", help="where to write them (made if need be)")
    add(p, "--agent", action="append", default=[], metavar="NAME[:ENVS[:GROUPS]]",
        help="an agent identity (repeatable; default agent1): NAME (every environment and "
        "batch group), NAME:0,1 (environments 0 and 1, no batch groups), NAME:*:left (every "
        "environment, batch group left)")  # fmt: skip
    add(p, "--host", default="localhost", help="the host the agents connect to")
    add(p, "--port", type=int, default=7447, help="the supervisor's TLS port (7447)")
    add(p, "--prefix", default="cep", help="key-expression prefix (default cep)")
    add(p, "--days", type=int, default=365, help="how long the identities are valid")
    add(p, "--ca", metavar="CA.pem",
        help="issue from this existing authority (with --ca-key) instead of a new one: the "
        "folder's identities it signed are kept, the others issued (to add or revoke "
        "agents)")  # fmt: skip
    add(p, "--ca-key", metavar="CA-KEY.pem", help="the private key of --ca")
    add(p, "--force", action="store_true",
        help="replace the authority the folder holds already (without --ca, a folder with "
        "one is refused: every identity it made would stop working)")  # fmt: skip
    p.set_defaults(func=run_deploy)


def run_deploy(args) -> int:
    """Certificates and Zenoh configs for a secure test deployment (docs/deployment.md)."""
    require("deploy", "secure")
    from .service.secure import CertificateAuthority, make_deployment, parse_agent

    if (args.ca is None) != (args.ca_key is None):
        fail("--ca and --ca-key go together (the authority's certificate and key)")
    try:
        agents = [parse_agent(a) for a in args.agent] or [parse_agent("agent1")]
        ca = None if args.ca is None else CertificateAuthority.load(args.ca, args.ca_key)
        dep = make_deployment(args.folder, agents, args.host, port=args.port, prefix=args.prefix,
                              days=args.days, ca=ca, ca_key_path=args.ca_key,
                              force=args.force)  # fmt: skip
    except (ValueError, TypeError, OSError) as exc:
        fail(str(exc))
    print("\n".join(dep.describe(agents, from_existing_ca=ca is not None)))
    return 0


# ---------------------------------------------------------------------------------- serve
def serve(sub) -> None:
    from .service.daemon import DaemonOptions
    from .service.protocol import Limits

    p = sub.add_parser("serve", help="run the supervisor daemon over Zenoh")
    add(p, "--model", required=True, help="a model file or a built-in model name")
    add_options(p, DaemonOptions)
    add_options(p, Limits, only=["max_message_bytes"])
    add(p, "--log-level", default="info", choices=["debug", "info", "warning", "error"],
        help="what the daemon logs (JSON lines on stderr)")  # fmt: skip
    ZenohOptions.add_arguments(p)
    p.set_defaults(func=run_serve)


def run_serve(args) -> int:
    """Run the supervisor daemon until SIGINT/SIGTERM."""
    import zenoh

    from .service.daemon import Daemon, DaemonOptions
    from .service.logs import log_json
    from .service.protocol import Limits
    from .service.snapshot import SnapshotError

    log_json(args.log_level)
    if args.rerun or args.rerun_url:
        require("serve --rerun", "viz")
    model = _load(args.model)
    options = from_args(DaemonOptions, args, limits=from_args(Limits, args))
    if (options.resume or options.standby) and not options.snapshot:
        fail("serve --resume and --standby start from a snapshot: give its file with "
             "--snapshot PATH")  # fmt: skip
    if options.standby and not options.supervisor_id:
        fail("serve --standby takes the place of the daemon of its --id: give both the same --id")
    try:
        daemon = Daemon(model, ZenohOptions.from_args(args), options)
        unanswered = daemon.serve_forever()
    except SnapshotError as exc:  # --resume from a file that is no snapshot for this model
        fail(str(exc))
    except (zenoh.ZError, ValueError) as exc:  # e.g. the endpoint is taken, a bad config
        fail(f"cannot start the Zenoh session: {exc}")
    except OSError as exc:  # a file it writes (--record, --rerun) or reads (--zenoh-config)
        fail(str(exc))
    if unanswered:
        fail(f"stopped with {unanswered} inputs not answered", status=3)
    return 0


# ------------------------------------------------------------------------------ the task
def _fault_arguments(parser) -> None:
    from .adapters.camera_skeleton.feed import FaultConfig

    add_options(parser, FaultConfig, title="skeleton-tracker faults")
    group = next(g for g in parser._action_groups if g.title == "skeleton-tracker faults")
    add(group, "--no-self-filter", action="store_true",
        help="pass on keypoints on the robot's links as the worker (the self-filter is "
        "on)")  # fmt: skip


def _fault_config(args):
    from .adapters.camera_skeleton.feed import FaultConfig

    try:
        return from_args(FaultConfig, args)
    except ValueError as exc:
        fail(str(exc))


def _self_filter(args):
    """The skeleton feed's robot self-filter (docs/skeleton.md), or None with --no-self-filter."""
    from .adapters.camera_skeleton.selffilter import FilterConfig

    return None if args.no_self_filter else FilterConfig()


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
        fail(str(exc))
    Console(stderr=True).print(f"supervisor {', '.join(found)} over Zenoh")
    return ZenohSupervisor(client, env_base=args.env_base, group=group, timeout=args.timeout)


def _remote_arguments(p, supervisor_help: str, prefix: bool = False) -> None:
    """--supervisor (in this process, or a daemon over Zenoh) and what reaching one takes."""
    add(p, "--supervisor", choices=["in-process", "zenoh"], default="in-process",
        help=supervisor_help)  # fmt: skip
    if prefix:
        add(p, "--prefix", default="cep", help="key-expression prefix (zenoh)")
    add(p, "--env-base", type=int, default=0, help="wire env id of the first row (zenoh)")


def sim(sub) -> None:
    p = sub.add_parser("sim", help="run the MuJoCo simulation with the expert or a random policy")
    add(p, "--policy", choices=["expert", "random"], default="expert",
        help="the agent: the scripted expert or uniformly random actions")  # fmt: skip
    add(p, "--episodes", type=int, default=20, help="episodes to run (all environments)")
    add(p, "--envs", type=at_least_one, default=4, help="environments stepped together")
    add(p, "--scenario", help="fix the scenario (e.g. switch-side); default: drawn")
    add(p, "--seed", type=int, default=0, help="seed of the episodes' draws")
    add(p, "--corrective", action="store_true", help="execute the supervisor's corrections")
    add(p, "--model", default="hri_disassembly", help="the supervisor's model")
    _remote_arguments(p, "the engine in this process (default), or a daemon over Zenoh", True)
    add(p, "--batch-group",
        help="send each tick as one batch of this group (zenoh); default lock-step")  # fmt: skip
    add(p, "--timeout", type=float, default=5.0, help="seconds to wait for the daemon")
    add(p, "-q", "--quiet", action="store_true", help="no progress bar")
    add(p, "--skeleton", choices=["in-process", "zenoh"], default="in-process",
        help="the tracker: in this process with the faults below (default), or the "
        "`cep-supervisor skeleton` relay over Zenoh")  # fmt: skip
    add(p, "--skeleton-connect", default="tcp/127.0.0.1:7448",
        help="the relay's endpoint (default tcp/127.0.0.1:7448)")  # fmt: skip
    add(p, "--link", action="store_true",
        help="drive the simulated LBR iiwa through the CAN link (iiwa_fri), with its 3 N "
        "stop")  # fmt: skip
    add(p, "--can-interface", default="virtual", help="python-can interface (virtual)")
    add(p, "--can-channel", default="cep-iiwa", help="python-can channel")
    _fault_arguments(p)
    _ros2_commands().add_sim_arguments(p)
    ZenohOptions.add_arguments(p)
    add_backend(p)
    p.set_defaults(func=run_sim)


def run_sim(args) -> int:
    """Run the MuJoCo simulation with a reference controller and count the verdicts."""
    require("sim", "sim", *(("robot",) if args.link else ()))
    from .adapters.camera_skeleton.relay import ZenohSkeleton
    from .adapters.ros2.commands import sim_policy, sim_supervisor
    from .adapters.sim.agent import run_episodes
    from .adapters.sim.env import HriDisassemblyVectorEnv
    from .adapters.sim.task import TaskConfig
    from .adapters.sim.worker import SCENARIOS

    if args.scenario is not None and args.scenario not in SCENARIOS:
        fail(f"no scenario {args.scenario!r}; one of {', '.join(SCENARIOS)}")
    model = _load(args.model)
    supervisor = _zenoh_supervisor(args, group=args.batch_group)
    supervisor = sim_supervisor(args, model, supervisor)  # --ros2, --bag
    config = TaskConfig(skeleton=_fault_config(args), self_filter=_self_filter(args))
    physics = None
    if args.link:
        if args.envs != 1:
            fail("--link drives one robot: use --envs 1")
        from .adapters.iiwa_fri.robot import simulated_link

        physics = simulated_link(args.can_interface, args.can_channel)
    feed = None
    if args.skeleton == "zenoh":
        feed = ZenohSkeleton.connect(args.skeleton_connect, env_base=args.env_base,
                                     prefix=args.prefix, timeout=args.timeout)  # fmt: skip
    env = HriDisassemblyVectorEnv(
        args.envs, model=model, supervisor=supervisor, corrective=args.corrective,
        scenario=args.scenario, config=config, skeleton_feed=feed, physics=physics,
        backend=args.backend,
    )  # fmt: skip
    policy = sim_policy(args, len(model.action_names))  # --policy, or --action-topic
    name = f"{args.action_topic} (ROS 2)" if args.action_topic else args.policy
    wins = 0
    console = Console(stderr=True)
    with progress_bar("[bold]{task.description}", "episodes", console, not args.quiet) as bar:
        job = bar.add_task(f"{name} policy", total=args.episodes, note="")

        def finished(result) -> None:
            nonlocal wins
            wins += result.verdict == "success"
            done = bar.tasks[job].completed + 1
            bar.update(job, advance=1, note=f"success {wins / done:.1%}")

        try:
            summary = run_episodes(env, policy, args.episodes, args.seed, finished)
        finally:
            env.close()
            if not isinstance(policy, str):
                policy.close()
    title = f"{name} policy, {args.episodes} episodes: the supervisor's verdicts"
    out = Console(width=None if sys.stdout.isatty() else 132)
    out.print(summary.verdict_table(title))
    out.print(f"success rate: {summary.rate():.1%} ({name} policy)")
    return 0


def skeleton(sub) -> None:
    p = sub.add_parser(
        "skeleton", help="the skeleton-tracking feed over Zenoh (noise, dropouts, ...)"
    )
    add(p, "--from", dest="recording",
        help="send this recorded keypoint file (JSON Lines) instead of relaying the "
        "simulation")  # fmt: skip
    add(p, "--env", default="0", help="the environment a recording is sent to")
    add(p, "--fps", type=float, default=30.0, help="frame rate of a recording without t")
    add(p, "--fast", action="store_true", help="send a recording as fast as possible")
    add(p, "--loops", type=int, default=1, help="times to send a recording")
    _fault_arguments(p)
    add(p, "--seed", type=int, default=0, help="seed of the episodes' draws")
    add(p, "--prefix", default="cep", help="key-expression prefix (default cep)")
    ZenohOptions.add_arguments(p)
    p.set_defaults(func=run_skeleton)


def run_skeleton(args) -> int:
    """The skeleton feed over Zenoh: relay the simulation's ground truth through the tracker's
    faults, or send a recorded keypoint file."""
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
        fail(f"cannot start the Zenoh session: {exc}")
    try:
        if args.recording:
            try:
                sent = publish_recording(
                    session, args.recording, args.env, config, prefix=args.prefix, fps=args.fps,
                    seed=args.seed, realtime=not args.fast, loops=args.loops,
                )  # fmt: skip
            except (RecordingError, OSError) as exc:
                fail(str(exc))
            print(f"sent {sent} frames to {args.prefix}/{args.env}/skeleton")
            return 0
        relay = SkeletonRelay(session, config, prefix=args.prefix, seed=args.seed,
                              self_filter=_self_filter(args))  # fmt: skip
        counters = relay.serve_forever(ready=lambda: print(
            f"relaying {args.prefix}/*/skeleton/truth -> {args.prefix}/<env>/skeleton", flush=True
        ))  # fmt: skip
        print(json.dumps(counters))
        return 0
    finally:
        session.close()


# ---------------------------------------------------------------------------- the agents
def _own_task_arguments(parser, default="") -> None:
    g = parser.add_argument_group(f"a Gymnasium environment of your own {default}".strip())
    add(g, "--env", help="a Gymnasium id, e.g. Reacher-v5, or MODULE:ID to import MODULE "
        f"first {default or '(default: the HRI simulation)'}")  # fmt: skip
    add(g, "--model",
        help="the model that judges it, a file or a built-in name (examples/reacher)")  # fmt: skip
    add(g, "--fields", metavar="MODULE:FUNCTION",
        help="where the samples' fields come from where the environment puts none in "
        "info['fields']: FUNCTION(env, obs, info), MODULE importable or a .py file")  # fmt: skip


def _own_task(args, kept=None) -> dict:
    """A user's own task (--env, --model, --fields, --reward) as `train.Run` fields, checked
    against its model before anything is trained: an error exit that says what and where.
    `kept`: a checkpoint's Run, whose task the options not given keep."""
    from .policies.environments import own_task

    try:
        return own_task(args.env, args.model, getattr(args, "fields", None),
                        getattr(args, "reward", None), kept,
                        getattr(args, "supervisor", "in-process"))  # fmt: skip
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        raise SystemExit(1) from None
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None


PROGRESS_LINE_S = 30.0  # without a terminal, `train` prints where it stands this often


def train(sub) -> None:
    from .policies.run import Run

    p = sub.add_parser("train", help="train SAC, DDPG or PPO with the supervisor's feedback")
    add_options(p, Run, only=["agent", "feedback", "steps", "seed", "envs", "preset",
                              "action_range"])  # fmt: skip
    add(p, "--set", action="append", metavar="NAME=VALUE",
        help="a hyperparameter over the preset's, e.g. --set imitation_weight=5 (repeatable; "
        "the names: docs/policies.md)")  # fmt: skip
    add(p, "--out", help="folder for the curve and checkpoints")
    add_options(p, Run, only=["eval_every", "eval_episodes", "eval_seeds"])
    _remote_arguments(p, "the engine in this process, or a daemon over Zenoh")
    add(p, "--timeout", type=float, default=5.0, help="seconds to wait for the daemon")
    add(p, "-q", "--quiet", action="store_true", help="no progress bar")
    _own_task_arguments(p)
    add(p, "--reward", choices=["supervisor", "env"],
        help="what the agent learns from: the supervisor's feedback (default), or the "
        "environment's own reward (--env), the supervisor judging only (a baseline)")  # fmt: skip
    ZenohOptions.add_arguments(p)
    add_options(p, Run, only=["backend"])
    p.set_defaults(func=run_train)


def run_train(args) -> int:
    """Train an agent with the supervisor's feedback; a progress bar, a learning curve (CSV),
    checkpoints (best.pt, last.pt) in --out."""
    require("train", "train", "sim")
    from .policies.train import Run, agent_config, parse_overrides, train

    try:
        run = from_args(
            Run, args, overrides=parse_overrides(args.set), **_own_task(args),
            out=args.out or f"runs/{args.agent}-{args.feedback}-{args.seed}",
        )  # fmt: skip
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
                        f"{row['train_success']:.1%}, {row['sps']:.0f} steps/s", soft_wrap=True,
                    )  # fmt: skip
            elif bar_shown:
                bar.update(job, completed=status.step)
            elif lines_shown and time.monotonic() >= next_line:
                next_line = time.monotonic() + PROGRESS_LINE_S
                console.print(status.line(), highlight=False, soft_wrap=True)

        result = train(run, supervisor=_zenoh_supervisor(args), progress=progress)
    print(
        f"{run.agent} {run.feedback}, {result['steps']} steps ({result['episodes']} training "
        f"episodes): the deterministic policy, no corrections executed, succeeded in "
        f"{result['final_success']:.1%} of {run.eval_episodes} evaluation episodes at the end"
        f" and in {result['best_success']:.1%} at its best evaluation (best.pt); curve and "
        f"checkpoints in {run.out}"
    )
    return 0


def eval_command(sub) -> None:
    p = sub.add_parser("eval", help="the success rate of a trained agent's checkpoint")
    p.add_argument("checkpoint", help="a checkpoint of `train` (best.pt or last.pt)")
    add(p, "--episodes", type=int, default=100, help="episodes to judge")
    add(p, "--seed", type=int, default=12345, help="seed of the episodes (unseen ones)")
    add(p, "--envs", type=at_least_one, default=8, help="environments stepped together")
    _own_task_arguments(p, "(default: the checkpoint's)")
    add_backend(p)
    p.set_defaults(func=run_eval)


def run_eval(args) -> int:
    """The success rate of a checkpoint's deterministic policy (no corrections executed)."""
    require("eval", "train", "sim")
    from dataclasses import replace

    from .policies.environments import environments_of
    from .policies.train import evaluate, load

    try:
        agent, run, scale = load(args.checkpoint)
    except OSError as exc:
        fail(f"cannot read the checkpoint: {exc}")
    except ValueError as exc:  # its environment cannot be made here (policies/usercode.py)
        fail(str(exc))
    run = replace(run, **_own_task(args, kept=run), backend=args.backend)
    success, ret = evaluate(agent, scale, args.episodes, args.seed, envs=args.envs,
                            environments=environments_of(run))  # fmt: skip
    print(f"{args.checkpoint} ({run.agent}, {run.feedback}): success {success:.1%} over "
          f"{args.episodes} episodes, mean return {ret:+.1f}")  # fmt: skip
    return 0


# ----------------------------------------------------------------------------------- demo
def example_streams() -> list[Path]:
    folder = resources.files("cep_supervisor").joinpath("models", "examples")
    return sorted(Path(str(p)) for p in folder.iterdir() if p.name.endswith(".jsonl"))


def demo(sub) -> None:
    p = sub.add_parser("demo", help="the main job: the daemon judging the simulated expert, "
                       "recorded and drawn")  # fmt: skip
    add(p, "--model", default="hri_disassembly", help=argparse.SUPPRESS)
    add(p, "--episodes", type=int, default=2, help="episodes per scenario (default 2)")
    add(p, "--seed", type=int, default=0, help="seed of the episodes' draws")
    add(p, "--out", default="cep-demo", help="folder for demo.mcap and demo.rrd")
    add_backend(p)
    p.set_defaults(func=run_demo)


def run_demo(args) -> int:
    """The main job, on the embedded default: a supervisor daemon on a loopback Zenoh peer, the
    MuJoCo simulation with the scripted expert as its agent for a few episodes of every
    scenario, an MCAP recording and a Rerun timeline, and a summary of what was judged."""
    require("demo", "sim", "viz")
    from .adapters.sim.agent import demo_table, local_daemon, run_through_daemon, situations_seen
    from .adapters.sim.worker import SCENARIOS

    model = _load(args.model)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    mcap, rrd = folder / "demo.mcap", folder / "demo.rrd"
    for path in (mcap, rrd):
        path.unlink(missing_ok=True)
    results = {}
    show = sys.stderr.isatty()
    with progress_bar("[bold]{task.description}", "scenarios", Console(stderr=True), show) as bar:
        job = bar.add_task("demo", total=len(SCENARIOS), note="")
        with local_daemon(model, record=mcap, rerun=rrd, backend=args.backend) as (daemon, client):
            for name in SCENARIOS:
                bar.update(job, description=name)
                results[name] = run_through_daemon(
                    client, model, name, args.episodes, env_prefix=f"{name}-", seed=args.seed
                )
                bar.advance(job)
            counters = dict(daemon.counters)
    console = Console(width=None if sys.stdout.isatty() else 150)
    title = (f"{model.name}: the daemon judging the simulated expert, {args.episodes} "
             "episodes per scenario")  # fmt: skip
    console.print(demo_table(title, results, situations_seen(mcap, list(results))))
    rejected = sum(v for key, v in counters.items() if key.startswith("rejected:"))
    console.print(f"daemon: {counters.get('samples_in', 0)} samples in, "
                  f"{counters.get('feedback_out', 0)} feedback out, "
                  f"{rejected} rejected")  # fmt: skip
    console.print(f"recording: {mcap} ({mcap.stat().st_size / 1024:.0f} KiB), timeline: {rrd}")
    console.print(f"see it: rerun {rrd}   replay it: cep-supervisor replay {mcap} --out fb.jsonl")
    return 0


# ---------------------------------------------------------------------------- the parser
#: every command: a function that adds its parser (its options, the function that runs it)
COMMANDS = [check, models, replay_command, recover, deploy, serve, sim, skeleton, train,
            eval_command, demo]  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cep-supervisor",
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        epilog="docs/language.md: the model language; docs/protocol.md: the wire protocol.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (*COMMANDS, _ros2_commands().add_parser):
        command(sub)
    return parser


def _ros2_commands():
    """The ROS 2 commands' module (adapters/ros2/commands.py; it imports no ROS 2 package)."""
    from .adapters.ros2 import commands

    return commands


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except Failed as failed:
        return failed.code


if __name__ == "__main__":
    raise SystemExit(main())
