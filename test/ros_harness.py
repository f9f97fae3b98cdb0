"""Helpers for tests that start real node processes and talk to them over real DDS.

Not a test module. The fixtures in ``conftest.py`` wrap these:

* :func:`allocate_domain` - a ``ROS_DOMAIN_ID`` per test module, derived from the module name
  and made exclusive across concurrent pytest processes on this machine with a lock file;
* :func:`ros_environment` - the environment for child processes (domain, localhost-only
  discovery, unbuffered output, the source tree on ``PYTHONPATH``);
* :class:`NodeProcess` - one node in its own process group, output to a log file,
  ``wait_ready()`` on its ``READY <name>`` line, ``signal()``, ``wait()``, ``kill()``;
* :class:`Listener` - an rclpy node in the test process with its own context and executor
  thread: collect messages, ``wait_for(topic, type, predicate)``, publish, call services,
  ``set_parameters`` on a remote node.

Everything that waits does so on a condition with a timeout; nothing sleeps blindly.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
import signal as _signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from soft_dosmc_ros.nodes import NODE_MODULES, resolve_executable  # noqa: E402

DOMAIN_MIN, DOMAIN_MAX = 1, 100
LOCK_DIR = Path(os.environ.get("SOFT_DOSMC_LOCK_DIR", "/tmp/soft_dosmc_ros_domains"))


def wait_until(condition: Callable[[], Any], timeout: float, interval: float = 0.01,
               message: str = "condition") -> Any:
    """Poll ``condition`` until it returns a truthy value; raise TimeoutError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {message}")
        time.sleep(interval)


# --------------------------------------------------------------------------------------------
# domains and environment


class DomainLease:
    """An exclusive ``ROS_DOMAIN_ID`` held through an flock'ed file until ``release()``."""

    def __init__(self, domain_id: int, handle) -> None:
        self.domain_id = domain_id
        self._handle = handle

    def release(self) -> None:
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None


def allocate_domain(key: str) -> DomainLease:
    """Deterministic first choice (hash of ``key`` into 1..100), then the next free one."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    span = DOMAIN_MAX - DOMAIN_MIN + 1
    start = int(hashlib.sha256(key.encode()).hexdigest(), 16) % span
    for step in range(span):
        domain = DOMAIN_MIN + (start + step) % span
        handle = open(LOCK_DIR / f"{domain}.lock", "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return DomainLease(domain, handle)
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {DOMAIN_MIN}..{DOMAIN_MAX} (locks in {LOCK_DIR})")


def ros_environment(domain_id: int, base: Optional[Mapping[str, str]] = None) -> dict[str, str]:
    """Environment for node processes: the domain, localhost discovery, unbuffered logs.

    Jazzy: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` is the current switch; the deprecated
    ``ROS_LOCALHOST_ONLY=1`` would print two warnings and override it, so it is removed.
    """
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("ROS_STATIC_PEERS", "")
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    path = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + path if path else "")
    return env


def node_command(executable: str, params_file: Optional[os.PathLike] = None,
                 ros_args: Sequence[str] = (), modules: Mapping[str, str] = NODE_MODULES,
                 env: Optional[Mapping[str, str]] = None) -> list[str]:
    """``<resolved executable> --ros-args [--params-file F] [ros_args...]``."""
    cmd = list(resolve_executable(executable, modules=modules, env=env))
    extra = []
    if params_file is not None:
        extra += ["--params-file", str(params_file)]
    extra += list(ros_args)
    if extra:
        cmd += ["--ros-args", *extra]
    return cmd


def write_params(path: os.PathLike, document: Mapping) -> Path:
    """Write a ROS parameter file (``{"/**": {"ros__parameters": {...}}, ...}``)."""
    import yaml

    path = Path(path)
    path.write_text(yaml.safe_dump(dict(document), sort_keys=False), encoding="utf-8")
    return path


# --------------------------------------------------------------------------------------------
# node processes


class NodeProcess:
    """A node started in its own process group with stdout+stderr in ``log_path``."""

    def __init__(self, cmd: Sequence[str], log_path: os.PathLike, env: Mapping[str, str],
                 name: Optional[str] = None, cwd: Optional[os.PathLike] = None) -> None:
        self.cmd = list(cmd)
        self.name = name
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=dict(env),
                                     cwd=str(cwd or REPO_ROOT), start_new_session=True)
        self.pgid = self.proc.pid  # start_new_session: the child leads its own group

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log().splitlines()[-lines:])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for_log(self, pattern: str, timeout: float) -> re.Match:
        regex = re.compile(pattern)

        def found():
            match = regex.search(self.log())
            if match is None and not self.alive():
                raise AssertionError(f"{self.name or self.cmd[0]} exited with "
                                     f"{self.proc.returncode} before /{pattern}/:\n{self.tail()}")
            return match

        try:
            return wait_until(found, timeout, interval=0.02, message=f"/{pattern}/ in log")
        except TimeoutError as error:
            raise AssertionError(f"{error}; log tail:\n{self.tail()}") from None

    def wait_ready(self, timeout: float = 20.0) -> None:
        suffix = re.escape(self.name) + r"\b" if self.name else ""
        self.wait_for_log(r"\bREADY " + suffix, timeout)

    def signal(self, signum: int = _signal.SIGINT) -> None:
        """Signal the whole process group (works the same for ``ros2 run`` wrappers)."""
        if self.alive():
            os.killpg(self.pgid, signum)

    def wait(self, timeout: float = 10.0) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name or self.cmd[0]} still running after {timeout} s:\n"
                                 f"{self.tail()}") from None

    def stop(self, signum: int = _signal.SIGINT, timeout: float = 10.0) -> int:
        self.signal(signum)
        return self.wait(timeout)

    def kill(self) -> None:
        """Teardown: SIGKILL the group if anything is left, always close the log."""
        try:
            if self.alive():
                os.killpg(self.pgid, _signal.SIGKILL)
                self.proc.wait(5)
            else:  # reap stragglers of the group, if any
                try:
                    os.killpg(self.pgid, _signal.SIGKILL)
                except ProcessLookupError:
                    pass
        finally:
            self._log.close()

    def __enter__(self) -> "NodeProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.kill()


# --------------------------------------------------------------------------------------------
# in-test ROS node


def drive_ik_frames(listener, publish: Callable[[int, Sequence[int]], None], base_ns: int,
                    topic: str = "/soft_arm/joint_states", tries: int = 60):
    """Feed ik_node mocap frames through ``publish(stamp_ns, segment_indices)``: an incomplete
    frame at ``base_ns`` (segment 0 only), then complete frames 10 ms apart (segments in reverse
    order) until one answer arrives on ``topic`` (best effort: the first ones may be lost while
    the subscription matches), then five more paced like a 100 Hz mocap, waiting for the answer
    to the last. Returns ``(first answer, stamps sent until it, the five stamps, last answer)``;
    AssertionError when ik_node never answers."""
    from sensor_msgs.msg import JointState

    def stamp_of(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    publish(base_ns, [0])
    sent, first = [], None
    for k in range(1, tries):
        stamp = base_ns + k * 10_000_000
        sent.append(stamp)
        publish(stamp, [1, 0])
        try:
            first = listener.wait_for(topic, JointState, timeout=0.2)
            break
        except TimeoutError:
            continue
    assert first is not None, f"no {topic} from ik_node after {tries - 1} frames"
    more = [sent[-1] + k * 10_000_000 for k in range(1, 6)]
    for stamp in more:
        publish(stamp, [0, 1])
        time.sleep(0.01)
    last = listener.wait_for(topic, JointState, lambda m: stamp_of(m) == more[-1], timeout=5.0)
    return first, sent, more, last


def parameter_value(value: Any):
    """Python value -> ``rcl_interfaces/ParameterValue`` with the type rclpy would infer
    (so an ``int`` really is sent as INTEGER: handy to test strict typing)."""
    from rclpy.parameter import Parameter

    return Parameter("x", value=value).get_parameter_value()


class Listener:
    """An rclpy node in the test process with its own context, spun in a background thread."""

    def __init__(self, name: str = "test_listener", domain_id: Optional[int] = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.context = Context()
        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID", "0"))
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._cond = threading.Condition()
        self._messages: dict[str, list] = {}
        self._subs: dict[str, Any] = {}
        self._pubs: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{name}-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - context shut down under us
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    # ---------------------------------------------------------------- subscriptions

    def subscribe(self, topic: str, msg_type, qos=None) -> None:
        if topic in self._subs:
            return
        from soft_dosmc_ros.nodes.common import CONTROL_QOS

        self._messages[topic] = []

        def on_message(msg, topic=topic):
            with self._cond:
                self._messages[topic].append(msg)
                self._cond.notify_all()

        self._subs[topic] = self.node.create_subscription(msg_type, topic, on_message,
                                                          qos or CONTROL_QOS)

    def wait_for_publishers(self, topic: str, msg_type, timeout: float = 10.0, count: int = 1,
                            qos=None) -> None:
        """Subscribe (if needed) and wait until ``count`` publishers are matched, so nothing
        published afterwards is lost to discovery."""
        self.subscribe(topic, msg_type, qos)
        sub = self._subs[topic]
        wait_until(lambda: sub.get_publisher_count() >= count, timeout,
                   message=f"{count} publisher(s) on {topic}")

    def messages(self, topic: str) -> list:
        with self._cond:
            return list(self._messages.get(topic, []))

    def count(self, topic: str) -> int:
        with self._cond:
            return len(self._messages.get(topic, []))

    def wait_for(self, topic: str, msg_type, predicate: Callable[[Any], bool] = lambda m: True,
                 timeout: float = 10.0, since: int = 0, qos=None):
        """First message on ``topic`` (index >= ``since``) satisfying ``predicate``."""
        self.subscribe(topic, msg_type, qos)
        deadline = time.monotonic() + timeout
        checked = since
        with self._cond:
            while True:
                received = self._messages[topic]
                for msg in received[checked:]:
                    if predicate(msg):
                        return msg
                checked = max(checked, len(received))
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no matching message on {topic} within {timeout} s "
                                       f"({len(received)} received)")
                self._cond.wait(remaining)

    # ---------------------------------------------------------------- publishing

    def publisher(self, topic: str, msg_type, qos=None):
        if topic not in self._pubs:
            from soft_dosmc_ros.nodes.common import CONTROL_QOS

            self._pubs[topic] = self.node.create_publisher(msg_type, topic, qos or CONTROL_QOS)
        return self._pubs[topic]

    def wait_for_subscribers(self, topic: str, msg_type, timeout: float = 10.0, count: int = 1,
                             qos=None) -> None:
        pub = self.publisher(topic, msg_type, qos)
        wait_until(lambda: pub.get_subscription_count() >= count, timeout,
                   message=f"{count} subscriber(s) on {topic}")

    def publish(self, topic: str, msg, qos=None) -> None:
        self.publisher(topic, type(msg), qos).publish(msg)

    # ---------------------------------------------------------------- services

    def call(self, srv_type, service: str, request, timeout: float = 10.0):
        client = self.node.create_client(srv_type, service)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {service} not available within {timeout} s")
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout):
                raise TimeoutError(f"no response from {service} within {timeout} s")
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node_name: str, values: Mapping[str, Any], timeout: float = 10.0):
        """Real ``rcl_interfaces/srv/SetParameters`` call on ``/<node_name>/set_parameters``."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import SetParameters

        request = SetParameters.Request()
        request.parameters = [ParameterMsg(name=name, value=parameter_value(value))
                              for name, value in values.items()]
        service = node_name if node_name.endswith("/set_parameters") else \
            "/" + node_name.strip("/") + "/set_parameters"
        return self.call(SetParameters, service, request, timeout).results

    def set_parameters_atomically(self, node_name: str, values: Mapping[str, Any],
                                  timeout: float = 10.0):
        """Real ``rcl_interfaces/srv/SetParametersAtomically``: all of ``values`` or none."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import SetParametersAtomically

        request = SetParametersAtomically.Request()
        request.parameters = [ParameterMsg(name=name, value=parameter_value(value))
                              for name, value in values.items()]
        service = "/" + node_name.strip("/") + "/set_parameters_atomically"
        return self.call(SetParametersAtomically, service, request, timeout).result

    def get_parameters(self, node_name: str, names, timeout: float = 10.0) -> list:
        """Real ``rcl_interfaces/srv/GetParameters``: the plain values (None if unset)."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        request = GetParameters.Request()
        request.names = list(names)
        service = "/" + node_name.strip("/") + "/get_parameters"
        values = self.call(GetParameters, service, request, timeout).values
        return [parameter_value_to_python(v) for v in values]

    # ---------------------------------------------------------------- teardown

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001
            pass
        try:
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> "Listener":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
