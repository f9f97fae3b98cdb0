"""The simulated plant, mocap emulation, estimation stage, pressure mapping and metrics."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from soft_dosmc_ros.core.actuation.mapper import PressureMapper
from soft_dosmc_ros.core.estimation.configuration import ConfigurationEstimator
from soft_dosmc_ros.core.errors import ConfigError, SimulationError
from soft_dosmc_ros.core.simulation.closed_loop import make_plant
from soft_dosmc_ros.core.simulation.metrics import compute_metrics
from soft_dosmc_ros.core.simulation.mocap import MocapEmulator
from soft_dosmc_ros.core.simulation.plant import SimulatedPlant, paper_disturbance
from soft_dosmc_ros.core.simulation.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[1] / "config"
EXPERIMENT = CONFIG / "paper_experiment.yaml"


@pytest.fixture(scope="module")
def experiment():
    return load_scenario(EXPERIMENT)


def _reference_solution(plant: SimulatedPlant, q0, p, t_end):
    def rhs(t, x):
        n = plant.arm.n
        return np.concatenate([x[n:], plant.accelerations(t, x[:n], x[n:], p)])

    x0 = np.concatenate([q0, np.zeros(plant.arm.n)])
    return solve_ivp(rhs, (0.0, t_end), x0, method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]


@pytest.mark.parametrize("integrator, tol", [("semi_implicit_euler", 2e-3), ("rk4", 1e-7)])
def test_fixed_step_plant_matches_adaptive_solver(experiment, integrator, tol):
    """Open loop under constant pressures (no regulator lag): the fixed-step integrator at
    1 kHz against scipy's DOP853. Semi-implicit Euler is first order: 2e-3 of the motion."""
    arm = experiment.true_arm()
    plant = SimulatedPlant(arm, internal_dt=1e-3, integrator=integrator)
    p = np.array([0.3e5, 0.0, 0.2e5, 0.0])
    q0 = np.array([0.05, -0.02, 0.1, 0.0])
    state = plant.initial_state(q0, p0=p)
    _, state = plant.advance(state, p, 0.5)
    ref = _reference_solution(plant, q0, p, 0.5)
    motion = np.abs(ref[: arm.n] - q0).max()
    assert motion > 0.05
    assert np.abs(state.q - ref[: arm.n]).max() < tol * max(motion, 1.0)


def test_pressure_on_chamber_bends_away_from_it(experiment):
    """Inflating chamber p3 (azimuth 180 deg, on -x) pushes seg2_dx positive (the lab's
    tau_x ~ p3 - p4), through the whole plant path."""
    plant = make_plant(experiment)
    state = plant.initial_state()
    p = np.array([0.0, 0.0, 0.4e5, 0.0])
    _, state = plant.advance(state, p, 1.0, np.random.default_rng(0))
    dx2 = state.q[experiment.arm.coordinate_names.index("seg2_dx")]
    dy2 = state.q[experiment.arm.coordinate_names.index("seg2_dy")]
    assert dx2 > 0.05 and abs(dy2) < 1e-6


def test_non_finite_command_vents(experiment):
    plant = make_plant(experiment)
    state = plant.initial_state(p0=0.3e5)
    p_meas, state = plant.advance(state, np.array([np.nan, 0.3e5, 0.3e5, 0.3e5]), 0.5,
                                  np.random.default_rng(0))
    assert np.all(np.isfinite(state.q)) and np.all(state.p_actual < 1e3)


def test_paper_disturbance_offsets_on_window():
    d = paper_disturbance(2)
    t = 15.0
    base = np.tile([np.sin(t), np.cos(t), np.sin(t / 2)], 2)
    assert np.allclose(d(t) - base, [4, 4, 3, 3, 5, 3])
    assert np.allclose(d(20.0), np.tile([np.sin(20.0), np.cos(20.0), np.sin(10.0)], 2))
    assert np.allclose(d(13.99), np.tile([np.sin(13.99), np.cos(13.99), np.sin(6.995)], 2))


def test_mocap_and_estimator_round_trip(experiment):
    arm = experiment.arm
    q = np.array([0.1, -0.2, 0.25, 0.05])
    mocap = MocapEmulator(arm, {})
    est = ConfigurationEstimator(arm, {"kind": "kalman"})
    state = est.initial_state()
    out, state = est.update(state, 0.0, mocap.capture(0.0, q, None).poses)
    assert np.abs(out.q - q).max() < 1e-9
    # A dropped body: no output, state kept, rejection counted.
    frame = mocap.capture(0.01, q, None)
    none, state2 = est.update(state, 0.01, frame.poses, np.array([True, False]))
    assert none is None and state2.rejected == 1 and state2.stamp == state.stamp


def test_mocap_noise_is_seeded(experiment):
    params = {"position_noise_m": 1e-3, "rotation_noise_rad": 1e-2, "drop_probability": 0.3}
    a = MocapEmulator(experiment.arm, params)
    q = np.zeros(4)
    f1 = [a.capture(0.0, q, np.random.default_rng(5)) for _ in range(1)][0]
    f2 = a.capture(0.0, q, np.random.default_rng(5))
    assert np.array_equal(f1.poses, f2.poses) and np.array_equal(f1.valid, f2.valid)
    R = f1.poses[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)


def test_pressure_mapper_limits_and_vent(experiment):
    mapper = PressureMapper(experiment.arm, experiment.controlled_index)
    rng = np.random.default_rng(0)
    upper = experiment.arm.actuation.input_upper
    for _ in range(200):
        p, vented = mapper.inputs(rng.normal(scale=2.0, size=2))
        assert not vented and np.all(p >= 0.0) and np.all(p <= upper + 1e-9)
    p, vented = mapper.inputs(np.array([np.nan, 0.1]))
    assert vented and np.array_equal(p, np.zeros(4))
    p, vented = mapper.inputs(np.array([0.1]))
    assert vented and np.array_equal(p, np.zeros(4))


def test_metrics_closed_forms():
    t = np.arange(0.0, 10.0, 0.01)
    q_d = np.where(t < 5.0, 1.0, 0.0)[:, None]
    # First-order response to each step with time constant 0.5 s.
    q = np.where(t < 5.0, 1.0 - np.exp(-t / 0.5), np.exp(-(t - 5.0) / 0.5) * (1 - np.exp(-10.0)))[:, None]
    m = compute_metrics(t, q, q_d, np.zeros_like(q), np.zeros_like(q, dtype=bool),
                        step_times=[0.0, 5.0], names=["x"])
    expected = -0.5 * np.log(0.02)          # enter the 2 % band
    assert abs(m["settling_time_s"][0]["settling_time_s"] - expected) < 0.011
    assert m["overshoot_pct"][0]["overshoot_pct"] == 0.0
    overshoot = q.copy()
    overshoot[(t > 1.0) & (t < 2.0)] = 1.1
    m2 = compute_metrics(t, overshoot, q_d, np.zeros_like(q), np.zeros_like(q, dtype=bool),
                         step_times=[0.0, 5.0], names=["x"])
    assert abs(m2["overshoot_pct"][0]["overshoot_pct"] - 10.0) < 1e-9


def test_a_step_response_ends_where_the_disturbance_switches():
    """A disturbance that starts inside a step's interval (the paper's offsets at 14 s, inside
    the 10 s step) is not part of that step's settling or overshoot: the response is judged
    until the onset, and the disturbance window's RMSE sees the rest."""
    t = np.arange(0.0, 10.0, 0.01)
    q_d = np.ones((t.size, 1))
    q = (1.0 - np.exp(-t / 0.5))[:, None]
    bump = (t >= 6.0) & (t < 7.0)                 # the disturbance pushes it out of band
    q[bump] += 0.2
    args = (t, q, q_d, np.zeros_like(q), np.zeros_like(q, dtype=bool))
    blind = compute_metrics(*args, step_times=[0.0], names=["x"])
    assert abs(blind["settling_time_s"][0]["settling_time_s"] - 7.0) < 0.011
    assert blind["overshoot_pct"][0]["overshoot_pct"] > 10.0
    for window in ((6.0, 8.0), (6.0, 20.0), (-1.0, 6.0)):
        m = compute_metrics(*args, step_times=[0.0], names=["x"], disturbance_window=window)
        assert abs(m["settling_time_s"][0]["settling_time_s"] + 0.5 * np.log(0.02)) < 0.011
        assert m["overshoot_pct"][0]["overshoot_pct"] == 0.0
    assert compute_metrics(*args, step_times=[0.0], names=["x"], disturbance_window=(
        6.0, 8.0))["disturbance_window_rmse"] > 0.1


def test_scenario_errors_name_the_key(tmp_path):
    text = EXPERIMENT.read_text().replace("duration_s: 16.0", "duration_s: -16.0")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"scenario\.duration_s: expected a positive value"):
        load_scenario(bad)
    text = EXPERIMENT.read_text().replace("integrator:", "integratr:")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"unknown key\(s\): plant\.integratr"):
        load_scenario(bad)


def test_scenario_mocap_input_maps_segments_to_topics_as_ik_node_subscribes():
    import copy

    import yaml

    document = yaml.safe_load(EXPERIMENT.read_text())
    sc = load_scenario(document)
    assert sc.mocap_input.msgtype == "geometry_msgs/msg/PoseStamped"
    assert sc.mocap_input.sources(sc.arm) == {"seg1": ("/vrpn_mocap/seg1_tip/pose", None),
                                              "seg2": ("/vrpn_mocap/seg2_tip/pose", None)}
    cases = {
        "transform": ({"mocap_pattern": "/mocap/{rigid_body}/tf"},
                      {"seg1": ("/mocap/seg1_tip/tf", None), "seg2": ("/mocap/seg2_tip/tf", None)}),
        "tf": ({"mocap_tf": "/tf_mocap"},
               {"seg1": ("/tf_mocap", "seg1_tip"), "seg2": ("/tf_mocap", "seg2_tip")}),
        "rigid_bodies": ({}, {"seg1": ("/rigid_bodies", "seg1_tip"),
                              "seg2": ("/rigid_bodies", "seg2_tip")}),
    }
    for kind, (topics, expected) in cases.items():
        doc = copy.deepcopy(document)
        doc["ik_node"]["ros__parameters"].update(mocap={"input": kind}, topics=topics)
        assert load_scenario(doc).mocap_input.sources(sc.arm) == expected, kind
    doc = copy.deepcopy(document)
    doc["ik_node"]["ros__parameters"]["mocap"] = {"input": "optitrack"}
    with pytest.raises(ConfigError, match=r"mocap\.input: expected one of .*'optitrack'"):
        load_scenario(doc)
    doc["ik_node"]["ros__parameters"].update(mocap={"input": "pose"},
                                             topics={"mocap_pattern": "/vrpn/pose"})
    with pytest.raises(ConfigError, match=r"topics\.mocap_pattern: .*'/vrpn/pose'"):
        load_scenario(doc)


@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "rk4"])
def test_plant_refuses_to_integrate_past_zero_segment_length(integrator):
    """Within its input limits the paper's 1-segment arm can be compressed through zero
    length (|tau_dL| <= 15 N against 1 N/m); advance must raise, naming the segment, rather
    than return the non-finite states that follow. A state inside the range passes."""
    sc = load_scenario(CONFIG / "paper_sim_1seg.yaml")
    plant = make_plant(sc)
    plant = SimulatedPlant(plant.arm, disturbance=plant.disturbance, internal_dt=1e-3,
                           integrator=integrator)
    state = plant.initial_state()
    _, state = plant.advance(state, np.array([0.0, 0.0, 15.0]), 0.1)     # stretching: fine
    assert np.isfinite(state.q).all() and state.q[2] > 0.0
    state = plant.initial_state()
    compress = np.array([0.0, 0.0, -15.0])
    with pytest.raises(SimulationError, match=r"seg1 length .* positive length"):
        for k in range(1, 1001):
            _, state = plant.advance(state, compress, k * 0.002)
    assert state.q[2] > -1.0 and np.isfinite(state.q).all()     # the last state returned
    # one long advance (a real-time plant after a stall): the shortened segment keeps a
    # positive definite inertia and, checked only at the end, ran on until the inertia went
    # singular at q ~ 1e91; checked every substep, the cause is named
    with pytest.raises(SimulationError, match=r"seg1 length .* positive length"):
        plant.advance(plant.initial_state(), compress, 2.0)


def test_plant_accelerations_reuse_the_state_terms_only_for_the_same_state():
    """The arm keeps the last state's model terms: the same (q, qd) under another input gives
    exactly a fresh arm's result, and a state changed in place is re-evaluated."""
    sc = load_scenario(CONFIG / "paper_sim_2seg.yaml")
    plant = make_plant(sc)

    def fresh_qdd(q, qd, p):                  # a new arm object: nothing remembered
        arm = make_plant(sc).arm
        return arm.accelerations(q, qd, plant.actuation.A @ p) + plant.disturbance(0.3)

    rng = np.random.default_rng(11)
    q, qd = rng.uniform(-0.5, 0.5, plant.arm.n), rng.normal(size=plant.arm.n)
    for _ in range(3):                       # first call evaluates, the next two reuse
        p = rng.uniform(plant.actuation.input_lower, plant.actuation.input_upper)
        assert np.array_equal(plant.accelerations(0.3, q, qd, p), fresh_qdd(q, qd, p))
    q[0] += 0.1                               # mutated in place: must not hit the old entry
    assert np.array_equal(plant.accelerations(0.3, q, qd, p), fresh_qdd(q, qd, p))
