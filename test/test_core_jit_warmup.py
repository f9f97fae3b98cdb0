"""``soft-dosmc warmup`` in a fresh process: every kernel it reaches compiles in nopython mode
(no object-mode or pure-Python fallback), a second process loads all of them from the cache
and compiles nothing, its report names the kernels the workload never called, and a third
with ``--if-needed`` finds the marker the others left and does nothing.

Cold (an empty cache) the first run compiles the whole core; ``scripts/test.sh`` runs the
warm-up before the suite, so here both runs are normally warm.
"""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REPORT = re.compile(r"^kernels: (\d+) of (\d+) ready: (\d+) compiled now, (\d+) loaded from the "
                    r"cache, (\d+) cached only inside their callers, (\d+) inlined into their callers$", re.M)


def warmup(*args: str, timeout: float = 900.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "soft_dosmc_ros.cli.main", "warmup", *args],
                          capture_output=True, text=True, cwd=str(REPO), timeout=timeout)


def test_warmup_compiles_in_nopython_mode_and_a_second_process_only_loads():
    first = warmup("--quiet")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "not in nopython mode" not in first.stdout
    ready, total, _compiled, _loaded, _cached, _inlined = map(int, REPORT.search(first.stdout).groups())
    assert total > 0 and ready > 0
    unused = total - ready
    if unused:
        assert f"never called by the warm-up ({unused}): soft_dosmc_ros.core." in first.stdout

    second = warmup("--quiet")
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    ready2, total2, compiled2, loaded2, _, _ = map(int, REPORT.search(second.stdout).groups())
    assert (ready2, total2) == (ready, total)
    assert compiled2 == 0, second.stdout        # everything came from the cache
    assert loaded2 > 0
    assert re.search(r"^warmup took [\d.]+ s", second.stdout, re.M)

    # the marker it left: --if-needed returns without running (or importing) anything
    skipped = warmup("--quiet", "--if-needed")
    assert skipped.returncode == 0 and "already done for these sources" in skipped.stdout
    assert "kernels:" not in skipped.stdout


def test_warmup_of_one_scenario_and_a_missing_file():
    one = warmup(str(REPO / "config" / "paper_experiment.yaml"), "--duration", "0.02")
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    assert "paper_experiment: run_closed_loop dosmc (kernel):" in one.stdout
    assert "paper_experiment: run_closed_loop dosmc (python):" in one.stdout
    assert "circle_tracking" not in one.stdout
    missing = warmup(str(REPO / "config" / "no_such.yaml"))
    assert missing.returncode == 1 and "no such scenario file" in missing.stderr
