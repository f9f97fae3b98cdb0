"""``soft-dosmc``: offline simulation, comparison and bag tools.

    soft-dosmc simulate --scenario FILE --controller NAME --out DIR [--overwrite]
    soft-dosmc compare  --scenario FILE --out DIR [--controllers a,b,...] [--overwrite]
    soft-dosmc bag-info BAG
    soft-dosmc warmup [SCENARIO ...] [--duration S] [--strict]
    soft-dosmc sweep    --scenario FILE --out DIR [--samples N] [--vary KEY=SPEC ...] [--resume]
    soft-dosmc render   BAG_OR_RUN_DIR --scenario FILE --out DIR [--times ... | --every S] [--compare ...]
    soft-dosmc identify BAG --scenario FILE --out DIR [--segments seg2] [--fit stiffness,...]

Each subcommand is a function ``command(...) -> int``; errors are one line on stderr.
Building the parser imports no model code: ``bag-info`` and the other bag readers never load
numba (about 100 MB of resident memory per process); the controller names are checked when
an option that takes one is parsed.
"""
from __future__ import annotations

import argparse
import sys
import time

from ..core.errors import ConfigError

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2


def _controllers() -> tuple[str, ...]:
    from ..core.simulation.scenario import CONTROLLERS
    return CONTROLLERS


def _controller_name(value: str) -> str:
    """argparse type of ``--controller``: one of the scenario module's CONTROLLERS."""
    if value not in _controllers():
        raise argparse.ArgumentTypeError(f"invalid choice: {value!r} (choose from "
                                         f"{', '.join(map(repr, _controllers()))})")
    return value


class Progress:
    """A tqdm bar on stderr for one run, called as ``progress(done, total)``; quiet unless
    stderr is a terminal (or ``enabled`` forces it either way)."""

    def __init__(self, label: str, enabled: bool | None = None) -> None:
        from tqdm import tqdm
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._bar = tqdm(desc=label, total=None, unit="tick", file=sys.stderr,
                         disable=not self.enabled, dynamic_ncols=True, leave=True)

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self._bar.total != total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)
        if done >= total:
            self._bar.close()


def _run_one(scenario, controller: str, progress: bool | None):
    from ..core.simulation.closed_loop import run_closed_loop
    from ..core.simulation.metrics import metrics_of_run
    bar = Progress(f"{scenario.name}/{controller}", progress)
    t0 = time.perf_counter()
    result = run_closed_loop(scenario, controller, progress=bar)
    wall = time.perf_counter() - t0
    metrics = metrics_of_run(result)
    metrics["wall_time_s"] = wall
    metrics["real_time_factor"] = scenario.duration_s / wall
    return result, metrics


def _input_limits(scenario):
    """``(lower, upper)`` of every actuator input of the scenario's arm (Pa for chambers)."""
    act = scenario.arm.actuation
    return act.input_lower, act.input_upper


def simulate_command(scenario_path: str, controller: str | None, out: str, *,
                     overwrite: bool = False, progress: bool | None = None) -> int:
    from ..core.simulation.metrics import markdown_table, summary_row
    from ..core.simulation.scenario import load_scenario
    from .report import plot_run, prepare_out_dir, write_json, write_timeseries_csv
    scenario = load_scenario(scenario_path)
    controller = controller or scenario.controller
    out_dir = prepare_out_dir(out, overwrite)
    result, metrics = _run_one(scenario, controller, progress)
    names = result.coordinate_names
    write_timeseries_csv(out_dir / "timeseries.csv", result.series, names, 0)
    write_json(out_dir / "metrics.json", metrics)
    is_pressure = any(s.actuation == "chambers" for s in scenario.arm.segments)
    plot_run(out_dir / "run.png", result.series, names,
             f"{scenario.name}: {controller} (offline simulation)", is_pressure=is_pressure,
             pressure_limits=_input_limits(scenario))
    print(markdown_table([summary_row(metrics)]))
    print(f"wrote {out_dir}/timeseries.csv, metrics.json, run.png "
          f"({metrics['wall_time_s']:.2f} s wall, {metrics['real_time_factor']:.1f}x real time)")
    return EXIT_OK


def compare_command(scenario_path: str, out: str, *, controllers=None, overwrite: bool = False,
                    progress: bool | None = None) -> int:
    from ..core.simulation.metrics import markdown_table, summary_row
    from ..core.simulation.scenario import load_scenario
    from ..viz.strobe import windows
    from .render import plot_strobe, shape_run_from_series
    from .report import plot_comparison, plot_run, prepare_out_dir, write_json
    scenario = load_scenario(scenario_path)
    controllers = list(controllers or _controllers())
    out_dir = prepare_out_dir(out, overwrite)
    all_metrics, series, shapes = {}, {}, []
    is_pressure = any(s.actuation == "chambers" for s in scenario.arm.segments)
    for controller in controllers:
        result, metrics = _run_one(scenario, controller, progress)
        all_metrics[controller] = metrics
        series[controller] = result.series
        plot_run(out_dir / f"run_{controller}.png", result.series, result.coordinate_names,
                 f"{scenario.name}: {controller} (offline simulation)", is_pressure=is_pressure,
                 pressure_limits=_input_limits(scenario))
        shapes.append(shape_run_from_series(controller, result.series, result.full_names,
                                            result.coordinate_names))
    write_json(out_dir / "metrics.json", all_metrics)
    plot_comparison(out_dir / "comparison.png", series, scenario.controlled.coordinate_names,
                    f"{scenario.name}: controllers compared")
    # the arm's shape, one row per controller (soft-dosmc render's figure)
    plot_strobe(out_dir / "strobe.png", shapes, scenario.arm,
                windows(shapes[0].time, shapes[0].q_d), title=f"{scenario.name}: offline")
    table = markdown_table([summary_row(m) for m in all_metrics.values()])
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    print(table)
    print(f"wrote {out_dir}/metrics.json, table.md, comparison.png, strobe.png, "
          "run_<controller>.png")
    return EXIT_OK


def bag_info_command(bag: str) -> int:
    from ..bags.info import bag_info_command as info
    return info(bag)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="soft-dosmc", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run one controller on a scenario offline")
    sim.add_argument("--scenario", required=True, help="scenario parameter file (config/*.yaml)")
    sim.add_argument("--controller", type=_controller_name, default=None,
                     help="law to run: dosmc, dosmc_nosat, gc_pid or ismc (default: the "
                          "scenario's controller_node.controller)")
    sim.add_argument("--out", required=True, help="output directory")
    sim.add_argument("--overwrite", action="store_true", help="write into a non-empty --out")
    sim.add_argument("--no-progress", action="store_true")
    cmp_ = sub.add_parser("compare", help="run every controller on the same plant")
    cmp_.add_argument("--scenario", required=True)
    cmp_.add_argument("--out", required=True)
    cmp_.add_argument("--controllers", default=None,
                      help="comma-separated subset of the controllers (default: all)")
    cmp_.add_argument("--overwrite", action="store_true")
    cmp_.add_argument("--no-progress", action="store_true")
    info = sub.add_parser("bag-info", help="topics, rates and gaps of a rosbag2 bag")
    info.add_argument("bag")
    _add_bag_commands(sub)
    from .warmup import add_parser as add_warmup
    add_warmup(sub)
    from .sweep import add_parser as add_sweep
    add_sweep(sub)
    from .render import add_parser as add_render
    add_render(sub)
    from .identify import add_parser as add_identify
    add_identify(sub)
    return parser


def _add_bag_commands(sub) -> None:
    """Subcommands that live in :mod:`soft_dosmc_ros.cli.bag_tools` (replay, analyze)."""
    try:
        from . import bag_tools
    except ImportError:
        return
    bag_tools.add_parsers(sub)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "simulate":
            return simulate_command(args.scenario, args.controller, args.out,
                                    overwrite=args.overwrite,
                                    progress=False if args.no_progress else None)
        if args.command == "compare":
            controllers = [c.strip() for c in (args.controllers or "").split(",") if c.strip()]
            bad = [c for c in controllers if c not in _controllers()]
            if bad:
                parser.error(f"--controllers: unknown {bad}; expected some of {list(_controllers())}")
            return compare_command(args.scenario, args.out, controllers=controllers,
                                   overwrite=args.overwrite,
                                   progress=False if args.no_progress else None)
        if args.command == "bag-info":
            return bag_info_command(args.bag)
        if hasattr(args, "handler"):
            return args.handler(args)
    except (ConfigError, FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_ERROR
    parser.error(f"unknown command {args.command}")
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
