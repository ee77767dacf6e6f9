"""Real ROS 2 in the tests: `cep-supervisor ros2` as a subprocess, and an rclpy peer (a
publisher and subscriber node of the test's own). DDS stays on loopback in a domain of this
test process's own (conftest.py sets it before rclpy starts; the subprocesses inherit it)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager


@contextmanager
def supervisor_node(*args: str, timeout: float = 60.0):
    """`cep-supervisor ros2 ARGS...` running (its stderr read in the background): yields
    (process, lines of stderr so far); SIGINT and its exit at the end."""
    cmd = [sys.executable, "-m", "cep_supervisor.cli", "ros2", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ)
    )
    lines: list[str] = []
    up = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line.rstrip())
            if "judging" in line:
                up.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + timeout
    while not up.wait(0.1):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the node did not start:\n" + "\n".join(lines))
    try:
        yield proc, lines
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        reader.join(timeout=5)


class Peer:
    """An rclpy node of the test's own, on its own context, spun on demand."""

    def __init__(self, name: str = "cep_test_peer"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list] = {}

    def publisher(self, cls, topic: str, reliable: bool = True):
        from cep_supervisor.adapters.ros2.node import qos

        return self.node.create_publisher(
            cls, topic, qos("reliable" if reliable else "sensor_data")
        )

    def subscribe(self, cls, topic: str):
        from cep_supervisor.adapters.ros2.node import qos

        box = self.received.setdefault(topic, [])
        self.node.create_subscription(cls, topic, box.append, qos("reliable", 1000))
        return box

    def spin_until(self, done, timeout: float = 20.0, what: str = "") -> None:
        deadline = time.monotonic() + timeout
        while not done():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def wait_matched(self, publishers, feedback_topic: str, timeout: float = 20.0) -> None:
        self.spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in publishers)
                and self.node.count_publishers(feedback_topic) > 0
            ),
            timeout,
            "the node to match the test's publishers",
        )

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def feedback_lines(messages) -> list[dict]:
    return [json.loads(m.data) for m in messages]
