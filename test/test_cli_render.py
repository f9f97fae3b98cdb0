"""``soft-dosmc render`` and the stroboscopic sampling behind it.

* the windows follow the reference steps by default, ``--times`` and ``--every`` otherwise;
  snapshots stay inside their window (before the next step) and fade early to late;
* a bag's run is the recorded ground truth with the reference on the controlled coordinates;
* render writes ``strobe.png`` (and the GIF) for the 16 s reference bag, alone and compared,
  and refuses a non-empty ``--out`` and a path that is no bag.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "paper_experiment_dosmc"
SCENARIO = REPO / "config" / "paper_experiment.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_windows_follow_steps_times_and_every():
    from soft_dosmc_ros.viz.strobe import reference_steps, windows

    t = np.arange(0, 1601) * 0.01
    q_d = np.where(t[:, None] < 8.0, -0.3, 0.2) * np.ones((1, 2))
    assert reference_steps(t, q_d) == [pytest.approx(8.0)]
    assert windows(t, q_d) == [(0.0, pytest.approx(8.0)), (pytest.approx(8.0), 16.0)]
    assert [w[0] for w in windows(t, q_d, times=[0, 5, 10])] == [0, 5, 10]
    assert len(windows(t, q_d, every=4.0)) == 4
    circle = np.stack([np.sin(t), np.cos(t)], axis=1)        # moving reference: no steps
    assert len(windows(t, circle, default_panels=3)) == 3
    with pytest.raises(ValueError, match="outside"):
        windows(t, q_d, times=[20.0])


def test_snapshots_stay_in_their_window_and_fade():
    from soft_dosmc_ros.viz.strobe import fading_alphas, snapshot_indices

    t = np.arange(0, 1601) * 0.01
    first = snapshot_indices(t, (0.0, 8.0), 5)
    last = snapshot_indices(t, (8.0, 16.0), 5, include_end=True)
    assert t[first[0]] == 0.0 and t[first[-1]] < 8.0 and len(first) == 5
    assert t[last[0]] == pytest.approx(8.0) and t[last[-1]] == 16.0
    alphas = fading_alphas(5)
    assert np.all(np.diff(alphas) > 0) and alphas[-1] == 1.0


def test_bag_run_is_the_ground_truth_with_the_reference():
    from soft_dosmc_ros.bags import open_bag
    from soft_dosmc_ros.cli.render import load_shape_run
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    arm = load_scenario(SCENARIO).arm
    run = load_shape_run(BAG, arm)
    with open_bag(BAG) as bag:
        truth = [np.asarray(m.position) for _, m in
                 bag.decoded("/soft_arm/ground_truth/joint_states")]
    assert run.q.shape == (len(truth), arm.n)
    np.testing.assert_array_equal(run.q, np.stack(truth))
    np.testing.assert_array_equal(run.q_ref[:, :2], run.q[:, :2])     # seg1: not controlled
    assert set(np.round(run.q_d[:, 0], 6)) == {-0.3, 0.2}
    np.testing.assert_array_equal(run.q_ref[:, 2:], run.q_d)


def test_render_writes_the_figure_and_the_animation(tmp_path, capsys):
    from soft_dosmc_ros.cli.main import main

    out = tmp_path / "strobe"
    assert main(["render", str(BAG), "--scenario", str(SCENARIO), "--out", str(out),
                 "--compare", str(BAG), "--animate", "gif", "--fps", "1"]) == 0
    printed = capsys.readouterr().out
    assert "2 run(s), 2 panel(s)" in printed
    assert (out / "strobe.png").read_bytes()[:8] == PNG_MAGIC
    assert (out / "animation.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    # a refused second write, and a path that is no bag
    assert main(["render", str(BAG), "--scenario", str(SCENARIO), "--out", str(out)]) == 1
    assert main(["render", str(tmp_path), "--scenario", str(SCENARIO),
                 "--out", str(tmp_path / "x")]) == 1
    assert "neither a bag" in capsys.readouterr().err
