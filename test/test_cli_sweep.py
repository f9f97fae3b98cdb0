"""``soft-dosmc sweep`` end to end: a real local process pool and a real Dask LocalCluster
(2 worker processes on loopback) on a 2 s version of the paper's experiment, interrupted and
resumed sweeps, failing samples, refusals before any run.

``samples.csv`` is compared byte for byte with the ``wall_time_s`` column (its last column,
the only one that measures rather than computes) dropped from both files.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest
import yaml

from soft_dosmc_ros.cli.main import main
from soft_dosmc_ros.cli.sweep import read_study, sweep_command
from soft_dosmc_ros.core.errors import ConfigError
from soft_dosmc_ros.core.sweep.outcome import WALL_TIME
from soft_dosmc_ros.core.sweep.plan import build_plan

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ["dosmc", "gc_pid"]
SAMPLES = 4


def without_wall_time(path: Path) -> str:
    rows = list(csv.reader(path.open(newline="", encoding="utf-8")))
    drop = rows[0].index(WALL_TIME)
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows([r[:drop] + r[drop + 1:] for r in rows])
    return out.getvalue()


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """The experiment cut to 2 s, with a sweep section over three plant knobs."""
    document = yaml.safe_load((ROOT / "config" / "paper_experiment.yaml").read_text())
    document["/**"]["ros__parameters"]["scenario"]["duration_s"] = 2.0
    document["sweep"] = {"samples": SAMPLES, "seed": 4, "controllers": CONTROLLERS,
                         "vary": {"sim_plant_node.plant.scale.mass": "rel(0.2)",
                                  "sim_plant_node.plant.scale.chamber_area": "rel(0.2)",
                                  "sim_plant_node.plant.mocap.latency_s":
                                      "uniform(0.0, 0.008)"}}
    path = tmp_path_factory.mktemp("study") / "short_experiment.yaml"
    path.write_text(yaml.safe_dump(document, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def pool_run(study, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pool") / "sweep"
    assert sweep_command(str(study), str(out), workers=2, progress=False) == 0
    return out


def test_the_local_pool_writes_every_sample_and_the_summary(pool_run):
    rows = list(csv.DictReader((pool_run / "samples.csv").open(newline="")))
    assert [(int(r["sample"]), r["controller"]) for r in rows] == \
        [(i, c) for i in range(SAMPLES) for c in CONTROLLERS]
    assert all(r["status"] == "ok" and r["error"] == "" for r in rows)
    # paired: both controllers of a sample ran on the same plant and noise seed
    for i in range(SAMPLES):
        pair = [r for r in rows if int(r["sample"]) == i]
        keys = ("seed", "sim_plant_node.plant.scale.mass", "sim_plant_node.plant.mocap.latency_s")
        assert all(pair[0][k] == pair[1][k] for k in keys)
    import json
    summary = json.loads((pool_run / "summary.json").read_text())
    assert set(summary["controllers"]) == set(CONTROLLERS)
    assert set(summary["win_rate"]) == {"gc_pid"}
    for name in ("boxes.png", "influence.png", "table.md", "sweep.json"):
        assert (pool_run / name).stat().st_size > 0


def test_a_dask_local_cluster_writes_the_same_file(study, pool_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        out = tmp_path / "dask"
        assert sweep_command(str(study), str(out), scheduler=cluster.scheduler_address,
                             progress=False, figures=False) == 0
    assert without_wall_time(out / "samples.csv") == without_wall_time(pool_run / "samples.csv")


def test_an_interrupted_sweep_resumes_to_the_same_file(study, pool_run, tmp_path):
    out = tmp_path / "interrupted"

    def interrupt(index, done):
        raise KeyboardInterrupt

    assert sweep_command(str(study), str(out), workers=1, progress=False, figures=False,
                         on_sample=interrupt) == 130
    kept = list(csv.DictReader((out / "samples.csv").open(newline="")))
    assert len(kept) == len(CONTROLLERS)            # the one finished sample, whole
    first = kept[0]["sample"]
    rerun = []
    assert sweep_command(str(study), str(out), workers=1, progress=False, figures=False,
                         resume=True, on_sample=lambda i, d: rerun.append(i)) == 0
    assert sorted(rerun) == [i for i in range(SAMPLES) if str(i) != first]
    assert without_wall_time(out / "samples.csv") == without_wall_time(pool_run / "samples.csv")
    resumed = list(csv.DictReader((out / "samples.csv").open(newline="")))
    assert [r[WALL_TIME] for r in resumed if r["sample"] == first] == \
        [r[WALL_TIME] for r in kept]                # kept, not recomputed


def test_resume_refuses_another_sweep(study, pool_run):
    with pytest.raises(ConfigError, match="another sweep"):
        sweep_command(str(study), str(pool_run), samples=SAMPLES + 1, resume=True,
                      progress=False)


def test_a_sample_that_raises_is_a_recorded_failure(study, tmp_path, capsys):
    # normal(1, 1) on the mass scale: some draws are negative, which the arm loader refuses
    # inside the worker; the check before the runs only tries the mean
    document, _, _ = read_study(study)
    spec = "normal(1.0, 1.0)"
    key = "sim_plant_node.plant.scale.stiffness"
    for seed in range(100):
        plan = build_plan(document, {key: spec}, samples=3, seed=seed, controllers=CONTROLLERS)
        signs = [plan.draws(i)[0] > 0 for i in range(3)]
        if any(signs) and not all(signs):
            break
    out = tmp_path / "failing"
    code = main(["sweep", "--scenario", str(study), "--out", str(out), "--samples", "3",
                 "--seed", str(seed), "--vary", f"{key}={spec}", "--workers", "1",
                 "--no-progress", "--no-figures"])
    assert code == 0
    rows = list(csv.DictReader((out / "samples.csv").open(newline="")))
    assert len(rows) == 3 * len(CONTROLLERS)
    for row in rows:
        negative = float(row[key]) <= 0
        assert (row["status"] == "failed") == negative
        if negative:
            assert "ConfigError" in row["error"] and "scale.stiffness" in row["error"]
            assert row["bounded"] == "false" and row["rmse"] == ""
    assert "| dosmc |" in capsys.readouterr().out


@pytest.mark.parametrize("vary, words", [
    ("sim_plant_node.plant.scale.mas=rel(0.2)", "sim_plant_node.plant.scale.mas"),
    ("sim_plant_node.plant.scale.mass=rel(2.0)", "rel(2.0)"),
    ("controller_node.dosmc.nu=uniform(0.3, 0.9)", "uniform(0.3, 0.9)"),
    ("sim_plant_node.plant.scale.mass", "KEY=SPEC"),
])
def test_a_bad_key_or_spec_is_refused_before_any_run(study, tmp_path, capsys, vary, words):
    out = tmp_path / "refused"
    code = main(["sweep", "--scenario", str(study), "--out", str(out), "--vary", vary,
                 "--no-progress"])
    assert code == 1
    assert words in capsys.readouterr().err
    assert not out.exists()


def _descendants(pid: int) -> list[int]:
    """Live descendants of ``pid`` (from /proc), e.g. a pool's worker processes."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, stack = [], [pid]
    while stack:
        for child in children.get(stack.pop(), []):
            out.append(child)
            stack.append(child)
    return out


def _still_running(pids, timeout_s: float) -> list[int]:
    """The processes of ``pids`` still alive (zombies count as gone) after waiting up to
    ``timeout_s`` for all of them to end."""
    import time

    def alive() -> list[int]:
        out = []
        for pid in pids:
            try:
                if "zombie" not in Path(f"/proc/{pid}/status").read_text():
                    out.append(pid)
            except FileNotFoundError:
                pass
        return out

    end = time.monotonic() + timeout_s
    while alive() and time.monotonic() < end:
        time.sleep(0.05)
    return alive()


def test_ctrl_c_at_a_terminal_keeps_whole_samples_and_resume_completes(study, tmp_path):
    """A real SIGINT to the command's process group (what Ctrl-C at a terminal sends: the
    CLI and its two pool workers alike) in the middle of a sweep: exit 130, only whole
    samples in samples.csv, no worker left, and --resume ends with the same file as an
    uninterrupted sweep."""
    import os
    import signal
    import subprocess
    import sys
    import time

    samples = "40"
    out = tmp_path / "ctrl_c"
    cmd = [sys.executable, "-X", "faulthandler", "-m", "soft_dosmc_ros.cli.main", "sweep", "--scenario", str(study),
           "--out", str(out), "--samples", samples, "--workers", "2", "--no-progress",
           "--no-figures"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # as at a terminal: SIGINT not ignored (a test run started in the background by a script
    # inherits it ignored, POSIX, and so would this child)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    csv_path = out / "samples.csv"

    def rows_written() -> int:
        try:
            return max(len(csv_path.read_text().splitlines()) - 1, 0)
        except FileNotFoundError:
            return 0

    deadline = time.monotonic() + 120.0
    while rows_written() < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"the sweep ended before the interrupt: {proc.communicate()}"
    workers = _descendants(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)             # faulthandler: where it hangs
        stdout, stderr = proc.communicate()
        pytest.fail(f"the sweep still runs 120 s after SIGINT:\n{stderr[-6000:]}")
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "--resume" in stderr

    # the pool's workers and multiprocessing's resource tracker notice the parent's end
    # through their pipes: give them a moment
    left = _still_running(workers, 20.0)
    assert not left, f"left running after the sweep exited: {left}"
    kept = list(csv.DictReader(csv_path.open(newline="")))
    assert 0 < len(kept) < int(samples) * len(CONTROLLERS)
    per_sample: dict[str, int] = {}
    for row in kept:
        per_sample[row["sample"]] = per_sample.get(row["sample"], 0) + 1
    assert set(per_sample.values()) == {len(CONTROLLERS)}, per_sample   # whole samples only

    assert main(["sweep", "--scenario", str(study), "--out", str(out), "--samples", samples,
                 "--workers", "2", "--no-progress", "--no-figures", "--resume"]) == 0
    reference = tmp_path / "uninterrupted"
    assert main(["sweep", "--scenario", str(study), "--out", str(reference), "--samples",
                 samples, "--workers", "2", "--no-progress", "--no-figures"]) == 0
    assert without_wall_time(csv_path) == without_wall_time(reference / "samples.csv")


def blas_threads_seen(*_task):
    """A stand-in for run_sample in a pool worker: what the worker's environment says."""
    import os
    return [os.environ.get(name) for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")]


def test_pool_workers_get_one_blas_thread_and_the_parent_keeps_its_environment(monkeypatch):
    import os

    from soft_dosmc_ros.cli import sweep as sweep_module

    for name in sweep_module.LocalPool.BLAS_THREADS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sweep_module, "run_sample", blas_threads_seen)
    before = dict(os.environ)
    pool = sweep_module.LocalPool(1)
    try:
        results = [future.result(timeout=120) for _index, future in pool.run([(0, 0, 0, 0)])]
    finally:
        pool.close(False)
    assert results == [["1", "1"]]
    assert dict(os.environ) == before


def test_a_killed_sweep_leaves_no_worker(study, tmp_path):
    """SIGKILL of the sweep (no handler runs): its pool workers get SIGTERM from the kernel
    and end, instead of waiting on their queue for good (seen: two 355 MB workers alive two
    hours after their parent was killed)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "soft_dosmc_ros.cli.main", "sweep", "--scenario", str(study),
           "--out", str(out), "--samples", "40", "--workers", "2", "--no-progress",
           "--no-figures"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    deadline = time.monotonic() + 120.0
    workers: list[int] = []
    while time.monotonic() < deadline and proc.poll() is None:
        workers = [pid for pid in _descendants(proc.pid)
                   if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")]
        if len(workers) >= 2 and (out / "samples.csv").exists():
            break
        time.sleep(0.05)
    assert proc.poll() is None and len(workers) >= 2, "the sweep ended before the kill"
    proc.kill()
    proc.wait(timeout=10)

    left = _still_running(workers, 30.0)
    for pid in left:                       # do not leave them to the next test
        os.kill(pid, signal.SIGKILL)
    assert not left, f"pool workers {left} outlived the killed sweep"
