"""The ROS 2 commands (docs/ros2.md): `cep-supervisor ros2` (the node), `check MODEL --topics
MAP`, `replay BAG --topics MAP [--out-bag]`, and the simulation's `--ros2` and `--bag`. The
command line (cep_supervisor/cli.py) only registers and dispatches them.
"""

from __future__ import annotations

import json
import os
import sys
import time
from importlib.util import find_spec
from pathlib import Path

from cep_supervisor.lang import ModelError
from cep_supervisor.service.options import add

INSTALL = "pip install 'cep-supervisor[ros2]'"


def require(command: str, *modules: str) -> None:
    """Exit with a message naming the extra where a module it brings is missing (rclpy may
    come from a sourced ROS 2 installation instead)."""
    missing = [m for m in modules if find_spec(m) is None]
    if missing:
        also = " (or source a ROS 2 installation)" if "rclpy" in missing else ""
        print(
            f"error: `cep-supervisor {command}` needs the ros2 extra ({', '.join(missing)} is "
            f"missing): {INSTALL}{also}",
            file=sys.stderr,
        )
        raise SystemExit(2)


def load_map(name: str, store=None):
    """The topic map, or an error exit: its problems with line and column (status 1), or a
    file that is not there (status 2)."""
    from .topicmap import load_topic_map

    try:
        return load_topic_map(name, store)
    except ModelError as exc:
        for diag in exc.diagnostics:
            print(diag, file=sys.stderr)
        raise SystemExit(1) from None
    except (FileNotFoundError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def checked_map(name: str, model, store=None):
    """The topic map checked against the model (errors: status 1)."""
    from .topicmap import check_against

    tmap = load_map(name, store)
    errors, warnings = check_against(tmap, model)
    for diag in errors:
        print(diag, file=sys.stderr)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if errors:
        raise SystemExit(1)
    return tmap


# ------------------------------------------------------------------------------ check
def check_topics(args, model) -> int:
    """`check MODEL --topics MAP`: the map against the model, and a summary of it."""
    require("check --topics", "rosbags")
    tmap = checked_map(args.topics, model)
    how = f"on each message of {tmap.trigger}" if tmap.trigger else f"at {tmap.rate:g} Hz"
    sync = f", synchronised by stamp (timeout {tmap.sync_timeout:g} s)" if tmap.sync else ""
    print(
        f"topic map {tmap.source}: {len(tmap.fields)} fields from {len(tmap.topics())} topics "
        f"for model {model.name}; a sample {how}{sync}, timed by the {tmap.stamp} stamp"
    )
    if args.verbose:
        for src in tmap.sources():
            where = f"previous {src.previous}" if src.previous else (
                f"{src.topic} ({src.type}) {src.path.text}"
            )  # fmt: skip
            print(f"  {src.name} <- {where}")
    return 0


# ------------------------------------------------------------------------------ the node
def add_parser(sub) -> None:
    """The `ros2` command's options."""
    from cep_supervisor.service.transport import ZenohOptions

    p = sub.add_parser(
        "ros2", help="a ROS 2 node: judge a robot's topics by a topic map, publish the feedback"
    )
    add(p, "--model", help="a model file or a built-in model name")
    add(p, "--topics", help="the topic map: a file, or a shipped one by name (hri_disassembly)")
    add(
        p,
        "--supervisor",
        choices=["in-process", "zenoh"],
        default="in-process",
        help="judge in this process (default), or forward to a running daemon over Zenoh",
    )
    add(p, "--prefix", default="cep", help="key-expression prefix (zenoh)")
    add(p, "--timeout", type=float, default=5.0, help="seconds to wait for the daemon")
    add(p, "--record", help="write the samples and feedback to this MCAP recording")
    add(p, "--name", default="cep_supervisor", help="the node's name")
    add(
        p,
        "--loopback",
        action="store_true",
        help="keep DDS on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the "
        "shipped loopback-only Fast DDS profile)",
    )
    add(p, "--domain-id", type=int, help="ROS_DOMAIN_ID for this node")
    add(p, "--duration", type=float, help="stop after this many seconds")
    add(
        p,
        "--loopback-profile",
        action="store_true",
        help="print the path of the shipped loopback-only Fast DDS profile and exit",
    )
    ZenohOptions.add_arguments(p)
    add(
        p,
        "--backend",
        choices=["auto", "numpy", "compiled"],
        help="the engine's executor (in-process; default: $CEP_SUPERVISOR_BACKEND, else auto)",
    )
    p.set_defaults(func=cmd_ros2)


def cmd_ros2(args) -> int:
    from .dds import loopback_profile, use_loopback

    if args.loopback_profile:
        print(loopback_profile())
        return 0
    if not args.model or not args.topics:
        print("error: `cep-supervisor ros2` needs --model and --topics", file=sys.stderr)
        return 2
    if args.loopback or args.domain_id is not None:
        if args.loopback:
            use_loopback(args.domain_id)
        else:
            os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    require("ros2", "rclpy", "rosbags")
    from cep_supervisor.cli import _load  # the model's errors as every command reports them

    model = _load(args.model)
    tmap = checked_map(args.topics, model)
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from .node import InProcessJudge, SupervisorNode

    judge = InProcessJudge(model) if args.supervisor == "in-process" else _zenoh_judge(args)
    rclpy.init(args=None, signal_handler_options=rclpy.signals.SignalHandlerOptions.ALL)
    try:
        node = SupervisorNode(model, tmap, judge, record=args.record, node_name=args.name)
    except ImportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    executor = make_executor()
    executor.add_node(node.node)
    print(
        f"{args.name}: judging {', '.join(tmap.topics())} by {model.name} ({judge.name}); "
        f"feedback on {tmap.namespace}/{{feedback,reward,verdict,hint,correction,active}}",
        file=sys.stderr,
        flush=True,
    )
    until = None if args.duration is None else time.monotonic() + args.duration
    try:
        while rclpy.ok() and (until is None or time.monotonic() < until):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        counts = dict(node.counters, problems=node.problems.total())
        node.close()
        executor.shutdown()
        rclpy.try_shutdown()
    print(json.dumps(counts), file=sys.stderr)
    return 0


def make_executor(context=None):
    """rclpy's EventsExecutor where there is one (far less work per callback than the
    single-threaded executor's wait sets), else the single-threaded executor."""
    try:
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    except ImportError:
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)


def _zenoh_judge(args):
    from cep_supervisor.service.client import SupervisorClient, SupervisorTimeout
    from cep_supervisor.service.transport import DEFAULT_LISTEN, ZenohOptions

    from .node import ZenohJudge

    options = ZenohOptions.from_args(args)
    if not options.connect and not options.config_file:
        options.connect = [DEFAULT_LISTEN]
    client = SupervisorClient(options=options, prefix=args.prefix)
    try:
        client.wait_for_supervisor(timeout=args.timeout)
    except SupervisorTimeout as exc:
        client.close()
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return ZenohJudge(client, timeout=args.timeout)


# ------------------------------------------------------------------------------ bags
def add_replay_arguments(parser) -> None:
    """`replay`'s options for bags."""
    add(
        parser,
        "--topics",
        help="INPUT is a rosbag2 bag (a directory, or one .mcap or .db3 file): form its samples "
        "by this topic map (docs/ros2.md)",
    )
    add(
        parser, "--out-bag", help="with --topics: write the bag with the feedback topics added here"
    )


def is_bag_replay(args) -> bool:
    return bool(getattr(args, "topics", None))


def cmd_replay_bag(args) -> int:
    """`replay BAG --topics MAP`: the bag's samples through the very replay of recordings (the
    same JSON Lines, events and timeline)."""
    from rich.console import Console

    from cep_supervisor.cli import REJECTED, REPLAYED, _load, progress_bar
    from cep_supervisor.cli import require as need
    from cep_supervisor.service.replay import ReplaySetupError, replay

    from .bag import (
        BagError,
        BagStats,
        bag_samples,
        check_bag,
        open_reader,
        replay_items,
        with_bag_types,
        write_out_bag,
    )
    from .former import Problems

    require("replay --topics", "rosbags")
    source = Path(args.input)
    if not source.exists():
        print(f"error: no such bag {source}", file=sys.stderr)
        return 2
    if args.model is None:
        print("error: a bag does not say which model judges it: give --model", file=sys.stderr)
        return 2
    if args.rrd:
        need("replay --rrd", "viz")
    model = _load(args.model)
    try:
        reader = open_reader(source)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    store = with_bag_types(reader)  # the bag's own message definitions beside the standard ones
    try:
        tmap = checked_map(args.topics, model, store=store)
    except SystemExit:
        reader.close()
        raise
    stats, problems = BagStats(), Problems()
    collected: list[tuple[int, dict]] = []
    out_file = open(args.out, "w", encoding="utf-8") if args.out else None
    events = open(args.events, "w", encoding="utf-8") if args.events else None
    sink = _FeedbackSink(out_file, collected, stats) if args.out_bag else out_file
    show = sys.stderr.isatty() and not args.quiet
    try:
        try:
            for warning in check_bag(reader, tmap, model):
                print(f"warning: {warning}", file=sys.stderr)
        except BagError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        total = sum(c.msgcount for c in reader.connections if c.topic == tmap.trigger) or None
        with progress_bar("replay", "samples", Console(stderr=True), show, transient=True) as bar:
            task = bar.add_task("replay", total=total, note="")

            def on_error(number, err):
                if not args.quiet:
                    print(f"message {number}: error: {err.code}: {err.detail}", file=sys.stderr)

            states = replay_items(bag_samples(reader, tmap, model, stats, problems, store))
            result = replay(
                model, None, sink, items=states,
                events_out=events, realtime=args.realtime, on_error=on_error,
                progress=lambda n: bar.update(task, completed=n) if n % 256 == 0 else None,
                rrd=Path(args.rrd) if args.rrd else None, view=args.view,
            )  # fmt: skip
    except ReplaySetupError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        reader.close()
        for fh in (out_file, events):
            if fh is not None:
                fh.close()
    rate = result.samples / result.seconds if result.seconds > 0 else float("inf")
    print(
        f"{stats.messages} bag messages ({result.samples} samples): {result.feedback} answered, "
        f"{result.rejected} rejected; {rate:,.0f} samples/s",
        file=sys.stderr,
    )
    for (name, code), count in sorted(problems.counts.items()):
        print(f"  {name}: {code} x{count}: {problems.first[(name, code)]}", file=sys.stderr)
    if args.out_bag:
        written = write_out_bag(source, Path(args.out_bag), collected, tmap.namespace,
                                model.action_names)  # fmt: skip
        print(f"{args.out_bag}: {written} messages, the feedback on {tmap.namespace}/*",
              file=sys.stderr)  # fmt: skip
    if args.rrd:
        print(f"Rerun recording: {args.rrd} (open it with: rerun {args.rrd})", file=sys.stderr)
    if stats.damaged:
        print(f"warning: {source} is damaged: reading stopped {stats.damaged}", file=sys.stderr)
        return 4
    return REPLAYED if result.rejected == 0 else REJECTED


class _FeedbackSink:
    """replay's `out` for `--out-bag`: each feedback line kept with its sample's log time (and
    written on to the JSON Lines file, where there is one)."""

    def __init__(self, out, collected: list, stats):
        self.out, self.collected, self.stats = out, collected, stats

    def write(self, line: str) -> None:
        if self.out is not None:
            self.out.write(line)
        fb = json.loads(line)
        self.collected.append((self.stats.times.get(fb["seq"], 0), fb))


# ------------------------------------------------------------------------------ the simulation
def add_sim_arguments(parser) -> None:
    g = parser.add_argument_group("ROS 2 (docs/ros2.md)")
    add(
        g,
        "--ros2",
        action="store_true",
        help="publish the robot, TCP, force, skeleton and task topics and take the feedback "
        "of a `cep-supervisor ros2` node (one environment)",
    )
    add(g, "--topics", default="hri_disassembly", help="the topic map (default hri_disassembly)")
    add(g, "--bag", help="write the episodes' topics to this rosbag2 bag (MCAP)")
    add(
        g,
        "--action-topic",
        help="take each tick's action from this topic (std_msgs/msg/Float64MultiArray), which "
        "an agent node sends in answer to the observation published on /hri/observation "
        "(one environment; instead of --policy)",
    )


def sim_policy(args, n_actions: int):
    """The simulation's agent: `--policy` in this process, or a ROS 2 agent node's actions
    with `--action-topic` (`sim.TopicPolicy`)."""
    if not args.action_topic:
        return args.policy
    if args.envs != 1:
        print("error: --action-topic is one robot's agent: use --envs 1", file=sys.stderr)
        raise SystemExit(2)
    require("sim --action-topic", "rclpy", "rosbags")
    from .sim import Ros2Unavailable, TopicPolicy

    try:
        return TopicPolicy(n_actions, command=args.action_topic, timeout=args.timeout)
    except Ros2Unavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def sim_supervisor(args, model, supervisor):
    """The simulation's judge for `--ros2` and/or `--bag` (else `supervisor` as it is)."""
    if not (args.ros2 or args.bag):
        return supervisor
    if args.envs != 1:
        print("error: --ros2 and --bag are one robot: use --envs 1", file=sys.stderr)
        raise SystemExit(2)
    if args.ros2:
        require("sim --ros2", "rclpy", "rosbags")
        from .sim import Ros2Supervisor, Ros2Unavailable

        try:
            supervisor = Ros2Supervisor(checked_map(args.topics, model), timeout=args.timeout)
        except Ros2Unavailable as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
    if args.bag:
        require("sim --bag", "rosbags")
        from cep_supervisor.adapters.sim.physics import CONTROL_DT
        from cep_supervisor.adapters.sim.supervision import InProcessSupervisor

        from .sim import BagWriter

        if Path(args.bag).exists():
            print(f"error: {args.bag} exists (a bag is a new folder)", file=sys.stderr)
            raise SystemExit(2)
        inner = supervisor or InProcessSupervisor(model, 1)
        supervisor = BagWriter(inner, checked_map(args.topics, model), Path(args.bag), CONTROL_DT)
    return supervisor
