"""Reference schedules: analytic derivatives, step instants, circle geometry, strict loading."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.config import Section
from soft_dosmc_ros.core.errors import ConfigError
from soft_dosmc_ros.core.simulation.reference import (CircleReference, RampReference,
                                                      StepReference, load_reference)

H = 1e-5


def assert_derivatives_match(ref, t, atol=1e-5):
    q_m, qd_m, _ = ref.at(t - H)
    q_p, qd_p, _ = ref.at(t + H)
    _, qd, qdd = ref.at(t)
    assert np.allclose((q_p - q_m) / (2 * H), qd, atol=atol)
    assert np.allclose((qd_p - qd_m) / (2 * H), qdd, atol=atol * 10)


def paper_steps(smoothing=0.0):
    return StepReference(["a", "b"], [0.0, 10.0, 20.0],
                         [[0.1, -0.2], [0.3, 0.0], [-0.1, 0.25]], smoothing)


def test_steps_happen_exactly_at_the_given_times():
    ref = paper_steps()
    assert ref.step_times() == (0.0, 10.0, 20.0)
    assert np.array_equal(ref.at(-1.0)[0], [0.1, -0.2])
    assert np.array_equal(ref.at(np.nextafter(10.0, 0.0))[0], [0.1, -0.2])
    assert np.array_equal(ref.at(10.0)[0], [0.3, 0.0])
    assert np.array_equal(ref.at(np.nextafter(20.0, 0.0))[0], [0.3, 0.0])
    assert np.array_equal(ref.at(20.0)[0], [-0.1, 0.25])
    assert np.array_equal(ref.at(1e6)[0], [-0.1, 0.25])
    for t in (3.0, 12.0, 25.0):
        _, qd, qdd = ref.at(t)
        assert not qd.any() and not qdd.any()


def test_smoothed_steps_blend_and_derivatives():
    ref = paper_steps(smoothing=2.0)
    assert np.array_equal(ref.at(10.0)[0], [0.1, -0.2])       # blend starts at the step time
    assert np.allclose(ref.at(12.0)[0], [0.3, 0.0])
    assert np.allclose(ref.at(11.0)[0], [0.2, -0.1])          # half way, by symmetry
    for t in np.linspace(10.01, 11.99, 23):
        assert_derivatives_match(ref, t)
    with pytest.raises(ConfigError, match="smoothing_s"):
        paper_steps(smoothing=10.5)


@settings(max_examples=30, deadline=None)
@given(knots=st.lists(st.tuples(st.floats(0.1, 5.0), st.floats(-1.0, 1.0), st.floats(-1, 1)),
                      min_size=2, max_size=6),
       frac=st.floats(0.05, 0.95))
def test_ramps_derivatives_equal_finite_differences(knots, frac):
    times = np.cumsum([k[0] for k in knots])
    values = [[k[1], k[2]] for k in knots]
    ref = RampReference(["x", "y"], times, values)
    assert ref.step_times() == ()
    for i in range(len(times) - 1):
        t = times[i] + frac * (times[i + 1] - times[i])
        assert_derivatives_match(ref, t, atol=1e-7)
        assert np.allclose(ref.at(times[i])[0], values[i])
    assert np.allclose(ref.at(times[-1] + 1.0)[0], values[-1])
    assert not ref.at(times[-1] + 1.0)[1].any()


@settings(max_examples=30, deadline=None)
@given(radius=st.floats(0.01, 1.0), period=st.floats(1.0, 20.0), phase=st.floats(-3.0, 3.0),
       ramp_in=st.sampled_from([0.0, 2.0]), clockwise=st.booleans(), t=st.floats(0.1, 30.0))
def test_circle_derivatives_equal_finite_differences(radius, period, phase, ramp_in, clockwise, t):
    ref = CircleReference(["dl", "dx", "dy"], ["dx", "dy"], [0.1, -0.2], radius, period,
                          phase, ramp_in, 0.0, clockwise, [0.05])
    if abs(t - ramp_in) > 1e-3:
        assert_derivatives_match(ref, t, atol=1e-6 * (1 + radius * 40 / period))
    q = ref.at(t)[0]
    assert q[0] == 0.05


def test_circle_radius_period_direction_and_ramp_in():
    ref = CircleReference(["dx", "dy"], ["dx", "dy"], [0.1, -0.2], 0.3, 8.0, 0.5)
    ts = np.linspace(0.0, 16.0, 400)
    points = np.array([ref.at(t)[0] for t in ts])
    assert np.allclose(np.hypot(points[:, 0] - 0.1, points[:, 1] + 0.2), 0.3)
    assert np.allclose(ref.at(3.0)[0], ref.at(11.0)[0])                 # period 8 s
    assert not np.allclose(ref.at(3.0)[0], ref.at(7.0)[0])
    assert np.allclose(ref.at(0.0)[0], [0.1 + 0.3 * math.cos(0.5), -0.2 + 0.3 * math.sin(0.5)])
    speed = np.linalg.norm(ref.at(2.0)[1])
    assert speed == pytest.approx(2 * math.pi * 0.3 / 8.0)
    # counter-clockwise: the angular momentum about the centre is positive
    q, qd, _ = ref.at(1.0)
    rel = q - [0.1, -0.2]
    assert rel[0] * qd[1] - rel[1] * qd[0] > 0
    cw = CircleReference(["dx", "dy"], ["dx", "dy"], [0.1, -0.2], 0.3, 8.0, 0.5, clockwise=True)
    q, qd, _ = cw.at(1.0)
    rel = q - [0.1, -0.2]
    assert rel[0] * qd[1] - rel[1] * qd[0] < 0
    ramped = CircleReference(["dx", "dy"], ["dx", "dy"], [0.1, -0.2], 0.3, 8.0, 0.0, 2.0)
    assert np.allclose(ramped.at(0.0)[0], [0.1, -0.2]) and not ramped.at(0.0)[1].any()
    assert np.hypot(*(ramped.at(1.0)[0] - [0.1, -0.2])) == pytest.approx(0.15)
    assert np.hypot(*(ramped.at(5.0)[0] - [0.1, -0.2])) == pytest.approx(0.3)


def test_load_steps_from_parameter_mapping():
    ref = load_reference({"reference": {
        "kind": "steps", "coordinates": ["seg2_dx", "seg2_dy"], "times_s": [0.0, 8.0],
        "values": [-0.3, -0.3, 0.2, 0.2]}})
    assert isinstance(ref, StepReference)
    assert ref.coordinates == ("seg2_dx", "seg2_dy")
    assert ref.step_times() == (0.0, 8.0)
    assert np.array_equal(ref.at(8.0)[0], [0.2, 0.2])
    section = Section({"kind": "ramps", "coordinates": ["a"], "times_s": [0.0, 2.0],
                       "values": [0.0, 1.0]}, "reference")
    ramp = load_reference(section)
    assert np.allclose(ramp.at(1.0)[1], [0.5])


def test_load_circle():
    ref = load_reference({"kind": "circle", "coordinates": ["seg1_dx", "seg1_dy", "seg1_dl"],
                          "circle": {"plane": ["seg1_dx", "seg1_dy"], "centre": [0.0, 0.0],
                                     "radius": 0.2, "period_s": 10.0, "ramp_in_s": 2.0,
                                     "hold_values": [0.01]}})
    assert isinstance(ref, CircleReference)
    assert ref.at(20.0)[0][2] == 0.01
    assert np.hypot(*ref.at(20.0)[0][:2]) == pytest.approx(0.2)


@pytest.mark.parametrize("mapping, key", [
    ({"kind": "steps", "coordinates": ["a"], "times_s": [0.0], "values": [1.0], "tims": 1.0},
     "reference.tims"),
    ({"kind": "steps", "coordinates": ["a", "b"], "times_s": [0.0, 8.0], "values": [1.0, 2.0]},
     "reference.values"),
    ({"kind": "steps", "coordinates": ["a"], "times_s": [0.0, 0.0], "values": [1.0, 2.0]},
     "reference.times_s"),
    ({"kind": "steps", "coordinates": ["a"], "times_s": [0.0], "values": [1.0],
      "circle": {"radius": 1.0}}, "reference.circle"),
    ({"kind": "steps", "coordinates": ["a"], "times_s": [0.0, 1.0], "values": [1.0, 2.0],
      "smoothing_s": 3.0}, "reference.smoothing_s"),
    ({"kind": "ramps", "coordinates": ["a"], "times_s": [0.0], "values": [1.0],
      "smoothing_s": 1.0}, "reference.smoothing_s"),
    ({"kind": "spiral", "coordinates": ["a"]}, "reference.kind"),
    ({"kind": "steps", "times_s": [0.0], "values": [1.0]}, "reference.coordinates"),
    ({"kind": "circle", "coordinates": ["a", "b"],
      "circle": {"plane": ["a", "b"], "radius": 0.1, "period_s": 5.0, "radus": 1.0}},
     "reference.circle.radus"),
    ({"kind": "circle", "coordinates": ["a", "b"],
      "circle": {"plane": ["a", "c"], "radius": 0.1, "period_s": 5.0}},
     "reference.circle.plane"),
    ({"kind": "circle", "coordinates": ["a", "b", "c"],
      "circle": {"plane": ["a", "b"], "radius": 0.1, "period_s": 5.0,
                 "hold_values": [0.0, 1.0]}}, "reference.circle.hold_values"),
    ({"kind": "circle", "coordinates": ["a", "b"],
      "circle": {"plane": ["a", "b"], "radius": -0.1, "period_s": 5.0}},
     "reference.circle.radius"),
    ({"kind": "circle", "coordinates": ["a", "b"], "times_s": [0.0],
      "circle": {"plane": ["a", "b"], "radius": 0.1, "period_s": 5.0}}, "reference.times_s"),
])
def test_loading_errors_name_the_key(mapping, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_reference(mapping)


@pytest.mark.parametrize("ref", [paper_steps(), paper_steps(smoothing=0.5),
                                 RampReference(["a", "b"], [0.0, 1.0], [[0.0, 0.1], [0.2, -0.1]]),
                                 CircleReference(["a", "b"], ["a", "b"], [0.0, 0.0], 0.1, 2.0,
                                                 ramp_in=0.5)])
def test_sampled_is_at_tick_by_tick_kept_and_read_only(ref):
    """``sampled(n, dt)``: the calls ``at(k dt)`` to the bit, computed once per (n, dt), and
    read-only (the runs that share it cannot change it for the others)."""
    q_d, qd_d, qdd_d = ref.sampled(300, 0.01)
    for k in (0, 1, 57, 99, 100, 101, 150, 299):
        for got, want in zip((q_d[k], qd_d[k], qdd_d[k]), ref.at(k * 0.01)):
            assert np.array_equal(got, want)
    assert q_d.shape == (300, 2) and not q_d.flags.writeable
    assert ref.sampled(300, 0.01)[0] is q_d
    assert ref.sampled(200, 0.01)[0].shape == (200, 2)
    with pytest.raises(ValueError):
        q_d[0, 0] = 1.0
