"""Write ``golden_series.npz``: closed-loop time series of every scenario and controller.

    python test/data/make_golden_series.py SOURCE_CHECKOUT OUT.npz

The shipped file was made from commit 99af16c (the last numpy core, before the numba
kernels of issue 11), so ``test_core_golden_series.py`` checks that the compiled core gives
the same answers. Every series is kept at 200 ticks spread evenly over the run (first and
last included), which is enough to see a divergence and keeps the file near 1 MB.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

KEYS = ("q", "qd", "d_hat", "u", "tau", "pressure_cmd", "pressure_meas")
SCENARIOS = ("paper_experiment", "circle_tracking", "paper_sim_1seg", "paper_sim_2seg")
ROWS = 200


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    source, out = Path(argv[0]).resolve(), Path(argv[1])
    sys.path.insert(0, str(source))
    from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
    from soft_dosmc_ros.core.simulation.scenario import CONTROLLERS, load_scenario
    arrays = {}
    for name in SCENARIOS:
        scenario = load_scenario(source / "config" / f"{name}.yaml")
        for controller in CONTROLLERS:
            series = run_closed_loop(scenario, controller).series
            rows = np.unique(np.linspace(0, len(series["time"]) - 1, ROWS).astype(int))
            arrays[f"{name}/{controller}/rows"] = rows
            for key in KEYS:
                arrays[f"{name}/{controller}/{key}"] = series[key][rows]
            print(name, controller, flush=True)
    np.savez_compressed(out, **arrays)
    return 0


if __name__ == "__main__":
    sys.exit(main())
