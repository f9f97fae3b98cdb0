"""``soft-dosmc sweep``: Monte-Carlo robustness sweeps and gain studies of a scenario.

    soft-dosmc sweep --scenario FILE --out DIR [--controllers a,b,...] [--samples N]
                     [--seed S] [--vary KEY=SPEC ...] [--workers K]
                     [--scheduler tcp://HOST:PORT] [--resume] [--overwrite] [--no-progress]

FILE is a scenario parameter file, or a study file whose ``sweep:`` section names one
(``sweep.scenario``, relative to the study file). The section holds the defaults
(``samples``, ``seed``, ``controllers``, ``bound``, ``vary: {KEY: SPEC}``); the command line
adds keys or overrides them. The plan (keys, specs, draws) is :mod:`soft_dosmc_ros.core.sweep`;
every key and spec is checked on the scenario before the first run.

Engines: a local process pool (``spawn`` start method: numba and fork do not mix; ``--workers``
processes, all cores by default) or a Dask cluster (``--scheduler``, ``dask.distributed``).
A sample is one task: its document is built in the worker from ``(seed, index)``, and every
controller runs on it there. Rows are appended to ``DIR/samples.csv`` as samples finish
(whole samples only); Ctrl-C keeps them and ``--resume`` runs the samples missing. At the
end the rows are sorted by sample and controller, so an interrupted and resumed sweep, or
one run on another engine or worker count, writes the same file (but the ``wall_time_s``
column), then ``summary.json``, the printed table and the figures.
"""
from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable, Sequence

from ..core.errors import ConfigError
from ..processes import end_with_parent

EXIT_OK, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 130
SWEEP_KEYS = ("scenario", "samples", "seed", "controllers", "bound", "vary")


# ----------------------------------------------------------------------------- the worker
def run_sample(base: dict, plan, index: int, bound: float) -> list[dict]:
    """Every controller of ``plan`` on sample ``index`` of the scenario ``base``: one row each
    (:mod:`soft_dosmc_ros.core.sweep.outcome`). A run that raises is a failed row with its
    message; this function itself only raises for a bug in the plan."""
    from ..core.simulation.closed_loop import run_closed_loop
    from ..core.simulation.scenario import load_scenario
    from ..core.sweep.outcome import WALL_TIME, failed_outcome, outcome_of_run

    ident = {"sample": int(index), "replicate": plan.replicate(index),
             "seed": plan.noise_seed(index)}
    ident.update(zip(plan.keys, plan.recorded(index)))
    scenario, problem = None, ""
    try:
        scenario = load_scenario(plan.document(base, index))
    except Exception as err:  # noqa: BLE001 - the sample's failure, recorded in its rows
        problem = f"{type(err).__name__}: {err}"
    rows = []
    for controller in plan.controllers:
        start = time.perf_counter()
        if scenario is None:
            outcome = failed_outcome(problem)
        else:
            try:
                # metrics only: no true disturbance series (an eighth of a run)
                outcome = outcome_of_run(run_closed_loop(scenario, controller,
                                                         ground_truth=False), bound)
            except Exception as err:  # noqa: BLE001 - likewise
                outcome = failed_outcome(f"{type(err).__name__}: {err}")
        rows.append({**ident, "controller": controller, **outcome,
                     WALL_TIME: time.perf_counter() - start})
    return rows


# ----------------------------------------------------------------------------- engines
def _ignore_interrupts(parent_pid: int = 0) -> None:
    """In a pool worker: Ctrl-C reaches the whole process group, but only the parent acts on
    it (it stops submitting and waits for the samples running), so a worker never dies
    half-way and the pool stays usable for the shutdown. And a worker ends with its parent
    (SIGTERM from the kernel, Linux ``prctl(PR_SET_PDEATHSIG)``): a sweep killed outright
    (SIGKILL, a crash) would otherwise leave its workers waiting on their queue for good."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    end_with_parent(parent_pid)


class LocalPool:
    """``workers`` processes of this machine (``spawn``); tasks as they finish."""

    #: one BLAS thread per worker: the workers already fill the cores, and OpenBLAS threads
    #: of their own spin beside the other workers' runs (measured here with 2 workers: 0.21 s
    #: a run of the experiment with one BLAS thread, 0.25-0.35 s with the default). Dask's
    #: workers get the same from its nanny. A value the user set is kept.
    BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def __init__(self, workers: int) -> None:
        self.pool = ProcessPoolExecutor(max_workers=workers,
                                        mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_ignore_interrupts,
                                        initargs=(os.getpid(),))
        self.name = f"local pool of {workers} worker(s)"

    def run(self, tasks):
        # The spawn start method launches the workers inside the first submits, with the
        # environment of that moment: set the BLAS variables only for them, and give this
        # process its own environment back.
        unset = [name for name in self.BLAS_THREADS if name not in os.environ]
        os.environ.update({name: self.BLAS_THREADS[name] for name in unset})
        try:
            futures = {self.pool.submit(run_sample, *task): task[2] for task in tasks}
        finally:
            for name in unset:
                os.environ.pop(name, None)
        for future in as_completed(futures):
            yield futures[future], future

    def close(self, cancel: bool) -> None:
        self.pool.shutdown(wait=True, cancel_futures=cancel)


class DaskCluster:
    """The workers of a Dask scheduler (``dask.distributed.Client(address)``); every worker
    needs this package (and its numba cache warmed, or it compiles on its first sample)."""

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError as err:
            raise ConfigError("--scheduler: dask.distributed is not installed (pip install "
                              "'soft_dosmc_ros[sweep]')") from err
        try:
            self.client = Client(address, timeout="20s")
        except (OSError, TimeoutError) as err:
            raise ConfigError(f"--scheduler {address}: cannot connect: {err}") from err
        self.name = f"Dask scheduler {address}"
        self.futures: list = []

    def run(self, tasks):
        from distributed import as_completed as dask_completed
        index = {}
        for task in tasks:
            future = self.client.submit(run_sample, *task, pure=False)
            index[future.key] = task[2]
            self.futures.append(future)
        for future in dask_completed(self.futures):
            yield index[future.key], future

    def close(self, cancel: bool) -> None:
        if cancel and self.futures:
            self.client.cancel(self.futures)
        self.client.close()


def _worker_count(workers: int | None) -> int:
    if workers is not None:
        if workers < 1:
            raise ConfigError(f"--workers: expected a positive integer, got {workers}")
        return workers
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# ----------------------------------------------------------------------------- inputs
def read_study(path: str | Path) -> tuple[dict, dict, Path]:
    """``(scenario document, sweep section, scenario path)`` of FILE (module doc)."""
    from ..core.config import read_yaml
    path = Path(path)
    document = read_yaml(path)
    section = document.pop("sweep", None) or {}
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: sweep: expected a mapping, got {section!r}")
    unknown = sorted(set(section) - set(SWEEP_KEYS))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) sweep.{', sweep.'.join(unknown)}; expected "
                          f"some of {list(SWEEP_KEYS)}")
    scenario_path = path
    if "scenario" in section:
        if not isinstance(section["scenario"], str):
            raise ConfigError(f"{path}: sweep.scenario: expected a file name, got "
                              f"{section['scenario']!r}")
        if set(document) - {"sweep"}:
            raise ConfigError(f"{path}: a study that names sweep.scenario holds nothing else, "
                              f"got {sorted(document)}")
        scenario_path = (path.parent / section["scenario"]).resolve()
        document = read_yaml(scenario_path)
        document.pop("sweep", None)
    return document, section, scenario_path


def parse_vary(items: Sequence[str]) -> dict[str, str]:
    """``["KEY=SPEC", ...]`` -> ``{KEY: SPEC}`` (ConfigError naming a malformed item)."""
    out = {}
    for item in items:
        key, sep, spec = item.partition("=")
        if not sep or not key.strip() or not spec.strip():
            raise ConfigError(f"--vary {item!r}: expected KEY=SPEC, e.g. "
                              f"sim_plant_node.plant.scale.mass=rel(0.2)")
        out[key.strip()] = spec.strip()
    return out


def _digest(document: dict) -> str:
    text = json.dumps(document, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ----------------------------------------------------------------------------- files
def _write_rows(handle, header: Sequence[str], rows: Sequence[dict]) -> None:
    from ..core.sweep.outcome import format_value
    writer = csv.writer(handle, lineterminator="\n")
    for row in rows:
        writer.writerow([format_value(row.get(column)) for column in header])
    handle.flush()


def read_rows(path: Path, header: Sequence[str]) -> list[dict]:
    """The complete rows of a ``samples.csv`` with this header (a line cut short by a kill
    is dropped); ConfigError when the header differs."""
    from ..core.sweep.outcome import parse_row
    with path.open("r", newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        first = next(reader, None)
        if first != list(header):
            raise ConfigError(f"{path}: its columns are not this sweep's ({first} against "
                              f"{list(header)})")
        return [parse_row(dict(zip(header, cells))) for cells in reader
                if len(cells) == len(header)]


def _sorted(rows: Sequence[dict], controllers: Sequence[str]) -> list[dict]:
    order = {c: i for i, c in enumerate(controllers)}
    return sorted(rows, key=lambda r: (int(r["sample"]), order.get(r["controller"], len(order))))


def _complete(rows: Sequence[dict], controllers: Sequence[str]) -> list[dict]:
    """The rows of samples that have a row for every controller (once each)."""
    seen: dict[int, dict[str, dict]] = {}
    for row in rows:
        seen.setdefault(int(row["sample"]), {}).setdefault(row["controller"], row)
    return [runs[c] for runs in seen.values() if set(controllers) <= set(runs)
            for c in controllers]


# ----------------------------------------------------------------------------- the command
def sweep_command(scenario: str, out: str, *, controllers: Sequence[str] | None = None,
                  samples: int | None = None, seed: int | None = None,
                  vary: Sequence[str] = (), workers: int | None = None,
                  scheduler: str | None = None, resume: bool = False, overwrite: bool = False,
                  progress: bool | None = None, figures: bool = True,
                  on_sample: Callable[[int, int], None] | None = None) -> int:
    """Run a sweep (module doc). ``on_sample(index, done)`` is called after each sample's
    rows are written (``done``: samples in the file so far)."""
    from ..core.simulation.scenario import CONTROLLERS, load_scenario
    from ..core.sweep.outcome import DEFAULT_BOUND, columns
    from ..core.sweep.plan import build_plan, check_plan
    from .report import prepare_out_dir, write_json

    document, section, scenario_path = read_study(scenario)
    specs = dict(section.get("vary") or {})
    if not isinstance(section.get("vary") or {}, dict):
        raise ConfigError(f"{scenario}: sweep.vary: expected a mapping KEY: SPEC")
    sources = {key: "sweep.vary" for key in specs}
    for key, spec in parse_vary(vary).items():
        specs[key] = spec
        sources[key] = "--vary"
    chosen = list(controllers or section.get("controllers") or CONTROLLERS)
    bad = [c for c in chosen if c not in CONTROLLERS]
    if bad or len(set(chosen)) != len(chosen):
        raise ConfigError(f"controllers: expected distinct names among {list(CONTROLLERS)}, "
                          f"got {chosen}")
    bound = section.get("bound", DEFAULT_BOUND)
    if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not bound > 0:
        raise ConfigError(f"sweep.bound: expected a positive number, got {bound!r}")
    plan = build_plan(document, specs, samples=samples if samples is not None
                      else section.get("samples"), seed=seed if seed is not None
                      else section.get("seed", 0), controllers=chosen, sources=sources)
    check_plan(plan, document)
    coordinates = load_scenario(document).controlled.coordinate_names
    header = columns(plan.keys, coordinates)
    record = {"scenario": str(scenario_path), "document_sha256": _digest(document),
              "bound": float(bound), **plan.record(), "columns": header}

    out_dir = Path(out)
    csv_path, plan_path = out_dir / "samples.csv", out_dir / "sweep.json"
    done_rows: list[dict] = []
    if resume:
        if not plan_path.is_file():
            raise ConfigError(f"--resume: {plan_path} not found (no sweep started in {out_dir})")
        before = json.loads(plan_path.read_text(encoding="utf-8"))
        if {k: v for k, v in before.items() if k != "scenario"} != \
                {k: v for k, v in record.items() if k != "scenario"}:
            raise ConfigError(f"--resume: {plan_path} describes another sweep (scenario, "
                              f"specs, samples, seed, controllers or bound differ)")
        if csv_path.is_file():
            done_rows = _complete(read_rows(csv_path, header), plan.controllers)
    else:
        prepare_out_dir(out_dir, overwrite)
        write_json(plan_path, record)
    with csv_path.open("w", newline="", encoding="utf-8") as handle:
        csv.writer(handle, lineterminator="\n").writerow(header)
        _write_rows(handle, header, _sorted(done_rows, plan.controllers))
    done = {int(r["sample"]) for r in done_rows}
    pending = [i for i in range(plan.total) if i not in done]

    print(f"sweep: {plan.total} samples x {len(plan.controllers)} controllers of "
          f"{load_scenario(document).name}; {len(done)} already in {csv_path}", file=sys.stderr)
    if pending:
        engine = DaskCluster(scheduler) if scheduler else LocalPool(
            min(_worker_count(workers), len(pending)))
        status = _run_pending(engine, document, plan, float(bound), pending, csv_path, header,
                              len(done), progress, on_sample)
        if status != EXIT_OK:
            return status
    return finish_sweep(out_dir, plan, header, figures=figures)


def _run_pending(engine, document, plan, bound, pending, csv_path, header, done, progress,
                 on_sample) -> int:
    from tqdm import tqdm
    from ..core.sweep.outcome import failed_outcome
    enabled = sys.stderr.isatty() if progress is None else progress
    bar = tqdm(total=plan.total, initial=done, desc="sweep", unit="sample", file=sys.stderr,
               disable=not enabled, dynamic_ncols=True)
    cancel = True
    try:
        with csv_path.open("a", newline="", encoding="utf-8") as handle:
            tasks = [(document, plan, index, bound) for index in pending]
            for index, future in engine.run(tasks):
                try:
                    rows = future.result()
                except BrokenProcessPool:
                    raise
                except Exception as err:  # noqa: BLE001 - a lost task is that sample's failure
                    ident = {"sample": index, "replicate": plan.replicate(index),
                             "seed": plan.noise_seed(index),
                             **dict(zip(plan.keys, plan.recorded(index)))}
                    rows = [{**ident, "controller": c,
                             **failed_outcome(f"worker: {type(err).__name__}: {err}")}
                            for c in plan.controllers]
                _write_rows(handle, header, rows)
                done += 1
                bar.update(1)
                if on_sample is not None:
                    on_sample(index, done)
        cancel = False
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {done} of {plan.total} samples are in {csv_path}; run the same "
              f"command with --resume for the rest", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenProcessPool as err:
        bar.close()
        print(f"error: a worker process died ({err}); {done} of {plan.total} samples are in "
              f"{csv_path}; --resume runs the rest", file=sys.stderr)
        return EXIT_ERROR
    finally:
        bar.close()
        engine.close(cancel)
    return EXIT_OK


def finish_sweep(out_dir: Path, plan, header, *, figures: bool = True) -> int:
    """Sort ``samples.csv``, write ``summary.json``, print the tables, draw the figures."""
    from ..core.sweep import stats
    from .report import write_json
    csv_path = out_dir / "samples.csv"
    rows = _sorted(read_rows(csv_path, header), plan.controllers)
    partial = csv_path.with_suffix(".csv.tmp")
    with partial.open("w", newline="", encoding="utf-8") as handle:
        csv.writer(handle, lineterminator="\n").writerow(header)
        _write_rows(handle, header, rows)
    partial.replace(csv_path)
    summary = stats.summarize(rows, plan.controllers)
    reference = plan.controllers[0] if "dosmc" not in plan.controllers else "dosmc"
    summary["influence"] = {metric: stats.influence(rows, plan.keys, reference, metric)
                            for metric in ("rmse", "settling_5pct_s")}
    grid_keys = [v.key for v in plan.grid_variations]
    if grid_keys:
        summary["grid"] = {c: stats.grid_summary(rows, grid_keys, c) for c in plan.controllers}
    summary["samples"] = plan.total
    write_json(out_dir / "summary.json", _json_safe(summary))
    table = summary_table(summary)
    if grid_keys:
        table += "\n\n" + grid_table(summary["grid"][reference], grid_keys, reference)
    ranked = summary["influence"]["rmse"][:3]
    if ranked:
        table += (f"\n\nmost influential on {reference}'s rmse (|Spearman rho|): "
                  + ", ".join(f"{key} {rho:.2f}" for key, rho in ranked))
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    print(table)
    written = ["samples.csv", "summary.json", "table.md"]
    if figures:
        written += _figures(out_dir, rows, plan, summary, reference, grid_keys)
    print(f"wrote {out_dir}/{', '.join(written)}")
    return EXIT_OK


def _figures(out_dir, rows, plan, summary, reference, grid_keys) -> list[str]:
    from .report import plot_gain_grid, plot_sweep_boxes, plot_sweep_influence
    names = ["boxes.png"]
    plot_sweep_boxes(out_dir / "boxes.png", rows, plan.controllers,
                     ("rmse", "settling_5pct_s", "overshoot_pct", "saturation_fraction"))
    ranked = [k for k, _ in summary["influence"]["rmse"]]
    if len(ranked) >= 2:
        plot_sweep_influence(out_dir / "influence.png", rows, ranked[0], ranked[1], reference)
        names.append("influence.png")
    if grid_keys and len(grid_keys) <= 2:
        plot_gain_grid(out_dir / "gain_grid.png", summary["grid"][reference], grid_keys,
                       reference)
        names.append("gain_grid.png")
    return names


def _json_safe(value):
    """inf (a failed or never-settled run in a quantile) becomes null in summary.json."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _fmt(value) -> str:
    if value is None:                    # inf: a failed or unbounded run, or never settled
        return "inf"
    return f"{value:.4g}"


TABLE_METRICS = ("rmse", "settling_5pct_s", "overshoot_pct", "saturation_fraction")


def summary_table(summary: dict) -> str:
    """Markdown: per controller the success rate, median / p90 / worst of the main metrics
    (``inf``: a failed or unbounded run, or one that never settled, in that quantile) and
    DOSMC's paired win rate (a tie, e.g. dosmc_nosat's identical run, counts one half)."""
    cols = ["controller", "runs", "failed", "success"] + \
        [f"{m} med / p90 / worst" for m in TABLE_METRICS] + \
        [f"{summary['reference']} wins ({summary['win_metric']})"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, entry in summary["controllers"].items():
        cells = [name, str(entry["runs"]), str(entry["failed"]),
                 "n/a" if entry["success_rate"] is None else f"{100 * entry['success_rate']:.1f} %"]
        for metric in TABLE_METRICS:
            q = entry["metrics"].get(metric)
            cells.append("n/a" if q is None else " / ".join(
                _fmt(_json_safe(q[k])) for k in ("median", "p90", "worst")))
        win = summary["win_rate"].get(name)
        cells.append("-" if win is None else f"{100 * win:.1f} %")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def grid_table(points: Sequence[dict], keys: Sequence[str], controller: str) -> str:
    """Markdown: ``controller``'s medians at every point of the gain grid."""
    cols = [*keys, "runs", "success", "rmse (median)", "settling_5pct_s (median)",
            "saturation_fraction (median)"]
    lines = [f"{controller} over the grid:", "", "| " + " | ".join(cols) + " |",
             "|" + "---|" * len(cols)]
    for p in points:
        cells = [f"{p[k]:.4g}" for k in keys] + [str(p["runs"]),
                                                f"{100 * p['success_rate']:.0f} %"]
        cells += [_fmt(_json_safe(p[m])) for m in ("rmse", "settling_5pct_s",
                                                   "saturation_fraction")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- argparse
def add_parser(sub) -> None:
    sp = sub.add_parser("sweep", help="Monte-Carlo robustness sweep or gain study of a scenario "
                                      "(local process pool or a Dask cluster)")
    sp.add_argument("--scenario", required=True,
                    help="scenario file, or a study file with a sweep: section")
    sp.add_argument("--out", required=True, help="output directory")
    sp.add_argument("--controllers", default=None,
                    help="comma-separated controllers (default: sweep.controllers, else all)")
    sp.add_argument("--samples", type=int, default=None,
                    help="random samples (per grid point); default sweep.samples")
    sp.add_argument("--seed", type=int, default=None, help="seed of every draw (sweep.seed, 0)")
    sp.add_argument("--vary", action="append", default=[], metavar="KEY=SPEC",
                    help="vary a parameter: uniform(lo,hi), normal(mean,std), "
                         "loguniform(lo,hi), rel(f), grid(lo,hi,n), choice(a,b,...)")
    sp.add_argument("--workers", type=int, default=None,
                    help="processes of the local pool (default: all cores)")
    sp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="run on a Dask cluster, e.g. tcp://HOST:8786")
    sp.add_argument("--resume", action="store_true",
                    help="complete the sweep in --out without rerunning finished samples")
    sp.add_argument("--overwrite", action="store_true", help="start over in a non-empty --out")
    sp.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    sp.add_argument("--no-progress", action="store_true")
    sp.set_defaults(handler=_handle)


def _handle(args) -> int:
    controllers = [c.strip() for c in (args.controllers or "").split(",") if c.strip()] or None
    return sweep_command(args.scenario, args.out, controllers=controllers, samples=args.samples,
                         seed=args.seed, vary=args.vary, workers=args.workers,
                         scheduler=args.scheduler, resume=args.resume,
                         overwrite=args.overwrite, figures=not args.no_figures,
                         progress=False if args.no_progress else None)
