"""The reference task over ROS 2 (docs/ros2.md, "The reference task over ROS 2"): the
simulation as a ROS 2 robot. `Ros2Supervisor` is a judge of the simulation (as
`adapters/sim/supervision.py`'s are) that publishes each tick's robot, TCP, force, skeleton
and task topics by the HRI topic map, and takes the feedback that `cep-supervisor ros2`
publishes for it; `BagWriter` writes the same messages to a rosbag2 bag instead (or beside).

One environment: a ROS 2 robot is one environment of the supervisor (`--envs 1`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from cep_supervisor.service.documents import FeedbackColumns

from .node import message_class, qos
from .publish import TopicWriter, rclpy_factory, rosbags_factory
from .topicmap import TopicMap, typestore


class Ros2Unavailable(RuntimeError):
    """No supervisor node answers on the map's topics."""


class Ros2Supervisor:
    """Judges the simulation's samples through a `cep-supervisor ros2` node (lock-step: each
    tick's topics, then its feedback)."""

    name = "ros2"

    def __init__(self, tmap: TopicMap, timeout: float = 5.0, node_name: str = "cep_hri_sim"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        self.tmap, self.timeout = tmap, timeout
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.writer = TopicWriter(tmap, rclpy_factory())
        self.publishers = {
            topic: self.node.create_publisher(message_class(msgtype), topic, qos("reliable", 10))
            for topic, msgtype in self.writer.topics.items()
        }
        self.answers: list[dict] = []
        self._sub = self.node.create_subscription(
            String, f"{tmap.namespace}/feedback", self._on_feedback, qos("reliable", 100)
        )
        self._reset = self._episode_pub = None
        if tmap.episodes.topic and tmap.episodes.kind == "number":
            self._episode_cls = message_class(tmap.episodes.type)
            self._episode_pub = self.node.create_publisher(
                self._episode_cls, tmap.episodes.topic, qos("reliable", 10)
            )
        if tmap.episodes.service:
            from std_srvs.srv import Trigger

            self._reset = self.node.create_client(Trigger, tmap.episodes.service)
        self.ticks = 0
        self._wait_for_node()

    def _on_feedback(self, msg) -> None:
        self.answers.append(json.loads(msg.data))

    def _spin_until(self, done, what: str) -> None:
        _spin_until(self.executor, done, f"no supervisor node: {what}", self.timeout)

    def _wait_for_node(self) -> None:
        feedback = f"{self.tmap.namespace}/feedback"
        self._spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in self.publishers.values())
                and self.node.count_publishers(feedback) > 0
                and (self._reset is None or self._reset.service_is_ready())
            ),
            f"no node subscribed to {', '.join(self.publishers)} and publishing {feedback}",
        )

    def judge(self, task, rows, reset: bool) -> FeedbackColumns:
        if task.n != 1:
            raise ValueError("a ROS 2 robot is one environment: use --envs 1")
        if reset and self._episode_pub is not None:
            self._episode_pub.publish(self._episode_cls(data=int(task.episode[0])))
        if reset and self._reset is not None:
            from std_srvs.srv import Trigger

            future = self._reset.call_async(Trigger.Request())
            self._spin_until(future.done, f"no answer from {self.tmap.episodes.service}")
        fields = {k: v[0] for k, v in task.fields().items()}
        msgs = self.writer.messages(fields, float(task.t[0]), action=task.action[0])
        self.answers.clear()
        for topic, msg in msgs.items():
            self.publishers[topic].publish(msg)
        self._spin_until(lambda: self.answers, f"no feedback for tick {self.ticks}")
        self.ticks += 1
        answer = self.answers.pop(0)
        if self.answers:  # lock-step: one answer per tick, and no other
            raise RuntimeError(f"{len(self.answers) + 1} answers to one tick: is another robot "
                               "publishing these topics?")  # fmt: skip
        return FeedbackColumns(messages=[answer])

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


class BagWriter:
    """Writes the simulation's ticks to a rosbag2 bag (MCAP) by the topic map: each tick's
    messages stamped with the episode's time `t`, logged on a clock that runs on across
    episodes (one control tick, `dt`, per sample). A judge wrapped around another, so that the
    bag holds exactly the samples that were judged."""

    name = "bag"

    def __init__(self, inner, tmap: TopicMap, path: Path, dt: float, start_ns: int = 10**18):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.inner, self.tmap = inner, tmap
        self.store = typestore()
        self.writer = TopicWriter(tmap, rosbags_factory(self.store))
        self.bag = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
        self.bag.open()
        self.connections = {
            topic: self.bag.add_connection(topic, msgtype, typestore=self.store)
            for topic, msgtype in self.writer.topics.items()
        }
        self.reset_conn = None
        if tmap.episodes.topic:
            self.reset_conn = self.bag.add_connection(
                tmap.episodes.topic, tmap.episodes.type, typestore=self.store
            )
        self.clock = start_ns
        self.dt_ns = int(round(dt * 1e9))
        self.ticks = 0

    def judge(self, task, rows, reset: bool):
        if task.n != 1:
            raise ValueError("a bag holds one robot's topics: use --envs 1")
        if reset:
            self._episode_message(int(task.episode[0]))
        fields = {k: v[0] for k, v in task.fields().items()}
        msgs = self.writer.messages(fields, float(task.t[0]), action=task.action[0])
        for k, (topic, msg) in enumerate(msgs.items()):
            data = self.store.serialize_cdr(msg, self.writer.topics[topic])
            self.bag.write(self.connections[topic], self.clock + k, data)
        self.clock += self.dt_ns
        self.ticks += 1
        return self.inner.judge(task, rows, reset)

    def _episode_message(self, episode: int) -> None:
        if self.reset_conn is None:
            return  # (a service call is no message: the bag's episodes follow its stamps)
        msgtype = self.tmap.episodes.type
        cls = self.store.types[msgtype]
        kind = self.tmap.episodes.kind
        msg = cls(data=episode) if kind == "number" else (
            cls(data=True) if msgtype.endswith("Bool") else cls()
        )  # fmt: skip
        self.bag.write(self.reset_conn, self.clock - 1, self.store.serialize_cdr(msg, msgtype))

    def close(self) -> None:
        self.bag.close()
        self.inner.close()


def _spin_until(executor, done, what: str, timeout: float) -> None:
    """Spin `executor` until `done()`; Ros2Unavailable saying `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while not done():
        left = deadline - time.monotonic()
        if left <= 0:
            raise Ros2Unavailable(f"{what} within {timeout} s")
        executor.spin_once(timeout_sec=min(left, 0.05))


OBSERVATION, COMMAND = "/hri/observation", "/hri/command"


class TopicPolicy:
    """The simulation's agent on ROS 2 (a policy of `run_episodes`): each tick's observation
    is published on `observation` (std_msgs/msg/Float64MultiArray, the environment's
    observation vector) and the tick's action is the next message on `command`
    (std_msgs/msg/Float64MultiArray, the action's components), which an agent node sends
    (`ActionNode`, or the user's own). Lock-step: one action per observation, and no other."""

    def __init__(self, n_actions: int, observation: str = OBSERVATION, command: str = COMMAND,
                 timeout: float = 5.0, node_name: str = "cep_hri_sim_agent"):  # fmt: skip
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float64MultiArray

        self.n_actions, self.timeout, self.command = n_actions, timeout, command
        self.ticks = 0  # actions taken
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._msg = Float64MultiArray()
        self.publisher = self.node.create_publisher(
            Float64MultiArray, observation, qos("reliable", 10)
        )
        self.actions: list = []
        self._sub = self.node.create_subscription(
            Float64MultiArray, command, self.actions.append, qos("reliable", 10)
        )
        _spin_until(
            self.executor,
            lambda: (
                self.publisher.get_subscription_count() > 0
                and self.node.count_publishers(command) > 0
            ),
            f"no agent node subscribed to {observation} and publishing {command}",
            timeout,
        )

    def __call__(self, obs):
        import numpy as np

        obs = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if len(obs) != 1:
            raise ValueError("a ROS 2 agent acts in one environment: use --envs 1")
        self.actions.clear()
        self._msg.data = obs[0].tolist()
        self.publisher.publish(self._msg)
        _spin_until(self.executor, lambda: self.actions,
                    f"no action on {self.command}", self.timeout)  # fmt: skip
        msg = self.actions.pop(0)
        if self.actions:
            raise RuntimeError(f"{len(self.actions) + 1} actions for one observation on "
                               f"{self.command}: is another agent publishing it?")  # fmt: skip
        action = np.asarray(msg.data, dtype=np.float64)
        if action.shape != (self.n_actions,):
            raise ValueError(f"{self.command}: an action has {self.n_actions} components, "
                             f"the message {action.size}")  # fmt: skip
        self.ticks += 1
        return action[None]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


class ActionNode:
    """An agent as a ROS 2 node: answers each observation on `observation` with
    `policy(observation)` on `command` (a function of a (1, D) observation to a (1, A)
    action: a trained policy, the scripted expert), spinning in a thread of its own. The
    other side of `TopicPolicy`, and an example of a user's agent node."""

    def __init__(self, policy, observation: str = OBSERVATION, command: str = COMMAND,
                 node_name: str = "cep_hri_agent"):  # fmt: skip
        import threading

        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float64MultiArray

        self.policy, self.answered = policy, 0
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.publisher = self.node.create_publisher(Float64MultiArray, command,
                                                    qos("reliable", 10))  # fmt: skip
        self._sub = self.node.create_subscription(
            Float64MultiArray, observation, self._act, qos("reliable", 10)
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _act(self, msg) -> None:
        import numpy as np
        from std_msgs.msg import Float64MultiArray

        action = np.asarray(self.policy(np.asarray(msg.data, dtype=np.float64)[None]))
        self.answered += 1
        self.publisher.publish(Float64MultiArray(data=action.reshape(-1).astype(float).tolist()))

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=5)


__all__ = ["ActionNode", "BagWriter", "Ros2Supervisor", "Ros2Unavailable", "TopicPolicy"]
