"""``/clock`` fuzzed on the chain's sim-time nodes (issue 13, section 2): ik_node,
observer_node, controller_node and pressure_node, run as ``scripts/run_sim.sh --lockstep
--container`` runs them (one process, ``use_sim_time``, pressure_node's widened watchdog) and
driven as the lockstep plant drives them (``fuzz_clock.py``), with bad clocks between the valid
ticks: time 0, jumps back (1 ms to 100 s), repeated ticks, jumps ahead (1 s to 1e9 s), the
int32 limit, ``nanosec`` >= 1e9 and a negative ``sec``.

What a bad clock does, by design: rclpy applies it (jumps back included) until the next valid
tick; the nodes order their inputs by the stamps those carry, and the clock enters only the
``stamp_future`` check (a stamp more than 1 s ahead of the clock is refused, statelessly: the
next valid tick lets the same stream through) and the latency figures of ``/diagnostics``;
and a stamp at or before the last one while the clock is back before it too is time started
again (``SoftArmNode.time_restarted``: the node starts over; it used to refuse every later
frame as ``stamp_not_advancing``, for good in a looping replay). A
negative ``sec``, which rclpy's time source cannot hold, used to raise inside the executor and
stop the node (exit 1): it is dropped and counted now (``SoftArmNode._guard_time_source``).
"""
from __future__ import annotations

import time

import pytest

import fuzz_clock as fcl
import fuzz_engine as fe
import ros_harness

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
SEED = 20261217
EXAMPLES = 60
FRAMES = 100


@pytest.fixture(scope="module")
def scenario():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    return load_scenario(CONFIG)


def test_time_source_drops_a_negative_clock(ros_domain):
    """In process: the time source's own subscription callback gets a ``/clock`` with
    ``sec = -1``; the node's clock keeps the last valid time, the message is counted, and
    a valid clock after it is applied (rclpy raised ``ValueError`` out of the callback)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from soft_dosmc_ros.nodes.common import SoftArmNode

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain)
    node = None
    try:
        node = SoftArmNode("clock_guard_probe", context=context, parameter_overrides=[
            Parameter("use_sim_time", Parameter.Type.BOOL, True)])
        callback = node._time_source._clock_sub.callback
        callback(fcl.valid_clock(5 * fe.NS))
        callback(fcl.bad_clock(("negative", -1), 5 * fe.NS))
        assert node.get_clock().now().nanoseconds == 5 * fe.NS
        callback(fcl.valid_clock(6 * fe.NS))
        assert node.get_clock().now().nanoseconds == 6 * fe.NS
        assert node.rejects.values() == {"rejects.clock.negative_time": 1}
        assert node.callback_stats.exceptions == 0, node.callback_stats.last_error
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_chain_survives_a_fuzzed_clock(start_node, listener, scenario, tmp_path):
    overlay = ros_harness.write_params(tmp_path / "lockstep.yaml", fcl.LOCKSTEP_PARAMS)
    proc = start_node("chain_container", name="ik_node", params=CONFIG,
                      ros_args=["--params-file", str(overlay)], ready_timeout=60.0)
    result = fcl.chain_campaign(listener, proc.alive, scenario, EXAMPLES, SEED, FRAMES)
    assert set(result.sent) == set(fcl.CLASSES), result.sent      # every class reached it
    assert not result.problems(), (result.problems(), proc.tail())

    # No latch: a clock held 30 s back refuses the stream (stamp_future at ik_node, the
    # first node); the next valid tick lets the same stream through again.
    chain = fcl.Chain(listener, scenario)
    last = result.last_ns

    def future_rejects(more_than: int = -1) -> int:
        values = fe.node_status(listener, "ik_node",
                                lambda v: int(v.get("rejects.mocap.stamp_future", 0)) > more_than)
        return int(values.get("rejects.mocap.stamp_future", 0))

    before = future_rejects()
    held = fcl.valid_clock(last - 30 * fe.NS)
    refused = 0
    for k in range(1, 41):           # /clock is best effort: held until frames are refused
        listener.publish("/clock", held)
        time.sleep(0.05)
        answered = chain.publish_frame(1000 + k, last + k * fe.PERIOD_NS, clock=False)
        refused += not fe.wait_for(answered, 0.5)
        if refused == 3:
            break
    assert refused == 3, f"a clock 30 s back refused {refused} of {k} frames"
    assert future_rejects(before) > before
    back = last + (k + 1) * fe.PERIOD_NS
    for attempt in range(10):        # /clock is best effort at the node: resend if lost
        answered = chain.publish_frame(2000 + attempt, back + attempt * fe.PERIOD_NS)
        if fe.wait_for(answered, fe.ANSWER_TIMEOUT_S):
            break
    else:
        raise AssertionError(f"no answer after the clock came back\n{proc.tail()}")

    # Time restarted (a looping replay, a restarted simulation): the clock and the stamps
    # jump back together. Each node starts over (time_restarts) instead of refusing every
    # later frame as stamp_not_advancing until the new time passes the old one.
    restart = fe.T0_NS
    for attempt in range(10):
        answered = chain.publish_frame(3000 + attempt, restart + attempt * fe.PERIOD_NS)
        if fe.wait_for(answered, fe.ANSWER_TIMEOUT_S):
            break
    else:
        raise AssertionError(f"no answer after the time restarted\n{proc.tail()}")
    for k in range(1, 6):
        answered = chain.publish_frame(3100 + k, restart + (attempt + k) * fe.PERIOD_NS)
        assert fe.wait_for(answered, fe.ANSWER_TIMEOUT_S), f"frame {k} after the restart"
    for node in ("ik_node", "observer_node", "controller_node"):
        values = fe.node_status(listener, node, lambda v: int(v.get("time_restarts", 0)) >= 1)
        assert int(values.get("time_restarts", 0)) >= 1, (node, values)
    assert proc.stop(timeout=15.0) == 0, proc.tail()
