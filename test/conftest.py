"""Shared pytest fixtures. The real-DDS fixtures come from ``ros_harness.py``:

* ``ros_domain`` (module): an exclusive ``ROS_DOMAIN_ID`` for the module, also exported in this
  process's ``os.environ`` (with localhost discovery) so in-test rclpy contexts use it;
* ``ros_env`` (module): the environment dict for node processes;
* ``listener`` (function): a :class:`ros_harness.Listener`, closed after the test;
* ``start_node`` (function): factory ``start_node(executable, name=None, params=None,
  ros_args=(), wait_ready=True)`` returning a :class:`ros_harness.NodeProcess`; every process
  is killed (process group, SIGKILL) at teardown.

Tests that do not use these fixtures never import rclpy.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

_TEST_DIR = Path(__file__).resolve().parent
if str(_TEST_DIR) not in sys.path:
    sys.path.insert(0, str(_TEST_DIR))

import ros_harness  # noqa: E402


@pytest.fixture(scope="module")
def ros_domain(request):
    lease = ros_harness.allocate_domain(request.module.__name__)
    saved = {key: os.environ.get(key) for key in
             ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY",
              "ROS_STATIC_PEERS")}
    os.environ.update({key: value for key, value in ros_harness.ros_environment(
        lease.domain_id, base={}).items() if key.startswith("ROS_")})
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    try:
        yield lease.domain_id
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        lease.release()


@pytest.fixture(scope="module")
def ros_env(ros_domain):
    return ros_harness.ros_environment(ros_domain)


@pytest.fixture
def listener(ros_domain, request):
    node = ros_harness.Listener(f"test_listener_{os.getpid()}", domain_id=ros_domain)
    try:
        yield node
    finally:
        node.close()


@pytest.fixture
def start_node(ros_env, tmp_path):
    processes: list[ros_harness.NodeProcess] = []

    def start(executable, name=None, params=None, ros_args=(), wait_ready=True,
              ready_timeout=20.0, log_name=None):
        params_file = params
        if isinstance(params, dict):
            params_file = ros_harness.write_params(
                tmp_path / f"{log_name or name or executable}_{len(processes)}.yaml", params)
        cmd = ros_harness.node_command(executable, params_file, ros_args, env=ros_env)
        log = tmp_path / f"{log_name or name or executable}_{len(processes)}.log"
        process = ros_harness.NodeProcess(cmd, log, ros_env, name=name)
        processes.append(process)
        if wait_ready:
            process.wait_ready(ready_timeout)
        return process

    try:
        yield start
    finally:
        for process in processes:
            process.kill()
