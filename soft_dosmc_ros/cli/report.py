"""Writing a run to disk: CSV time series, metrics.json and figures (matplotlib, Agg)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np


def prepare_out_dir(path: str | Path, overwrite: bool) -> Path:
    """Create ``path``; refuse a non-empty directory unless ``overwrite``."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"--out {out}: directory is not empty (use --overwrite)")
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_timeseries_csv(path: Path, series: dict, names, n_inputs: int) -> None:
    cols = [("time", None)]
    for key in ("q", "q_d", "qd", "q_meas", "qd_est", "d", "d_hat", "u", "tau", "zeta"):
        if key in series:
            cols += [(f"{key}_{n}", (key, i)) for i, n in enumerate(names)]
    for key in ("pressure_cmd", "pressure_meas"):
        if key in series:
            cols += [(f"{key}_{i}", (key, i)) for i in range(series[key].shape[1])]
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow([c for c, _ in cols])
        for k in range(len(series["time"])):
            row = []
            for _, ref in cols:
                v = series["time"][k] if ref is None else series[ref[0]][k, ref[1]]
                row.append(f"{float(v):.9g}")
            writer.writerow(row)


def write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False, default=_jsonable) + "\n",
                    encoding="utf-8")


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_run(path: Path, series: dict, names, title: str, *, pressure_unit: str = "bar",
             is_pressure: bool = True, pressure_limits=None, steps=None) -> None:
    """Configuration vs reference, inputs, disturbance and its estimate, saturation law
    (paper figs 2-4, 10).

    ``pressure_limits``: ``(lower, upper)`` per chamber (Pa), drawn dashed in each chamber's
    colour; ``series["pressure_time"]``, when present, is the time axis of
    ``pressure_cmd`` (a bag's commands have their own). ``steps``: reference step times (s),
    marked on every panel; by default found in ``q_d`` (isolated jumps only)."""
    from ..viz.strobe import reference_steps
    plt = _pyplot()
    t = series["time"]
    if steps is None:
        steps = reference_steps(t, series["q_d"])
    fig, axes = plt.subplots(4, 1, figsize=(9, 10.5), sharex=True)
    for i, n in enumerate(names):
        line, = axes[0].plot(t, series["q"][:, i], label=n)
        axes[0].plot(t, series["q_d"][:, i], "--", color=line.get_color(), lw=1)
    axes[0].set_ylabel("q (solid), q_d (dashed)")
    axes[0].legend(loc="best", fontsize=8)
    if is_pressure and "pressure_cmd" in series:
        scale = 1e-5 if pressure_unit == "bar" else 1.0
        tp = series.get("pressure_time", t)
        for j in range(series["pressure_cmd"].shape[1]):
            line, = axes[1].plot(tp, series["pressure_cmd"][:, j] * scale, lw=1.1,
                                 label=f"p{j + 1}")
            if pressure_limits is not None:
                for bound in (pressure_limits[0][j], pressure_limits[1][j]):
                    axes[1].axhline(bound * scale, ls=(0, (4, 3)), lw=0.8,
                                    color=line.get_color())
        axes[1].set_ylabel(f"pressure command ({pressure_unit})"
                           + ("\ndashed: limits" if pressure_limits is not None else ""))
    else:
        for i, n in enumerate(names):
            axes[1].plot(t, series["tau"][:, i], label=n)
        axes[1].set_ylabel("tau (N m)")
    axes[1].legend(loc="best", fontsize=8, ncol=2)
    if "d_hat" in series:
        for i, n in enumerate(names):
            color = f"C{i}"
            if "d" in series:
                axes[2].plot(t, series["d"][:, i], color=color, lw=1.4, label=f"d {n}")
            axes[2].plot(t, series["d_hat"][:, i], "--", color=color, lw=1.0,
                         label=f"d_hat {n}")
        if "d" in series:
            err = axes[2].twinx()
            for i, n in enumerate(names):
                err.plot(t, series["d"][:, i] - series["d_hat"][:, i], color=f"C{i}", lw=0.5,
                         alpha=0.5)
            err.set_ylabel("d - d_hat (thin, right)", fontsize=8)
            err.tick_params(labelsize=7)
        axes[2].set_ylabel("d (solid), d_hat (dashed)")
        axes[2].legend(loc="best", fontsize=7, ncol=2)
    for i, n in enumerate(names):
        axes[3].plot(t, series["zeta"][:, i], label=n)
    axes[3].set_ylabel("zeta (16)")
    axes[3].set_xlabel("time (s)")
    for ax in axes:
        for step in steps:
            ax.axvline(step, color="0.35", ls=":", lw=1.0)
    if steps:
        axes[0].text(steps[0], 1.0, " reference step", transform=axes[0].get_xaxis_transform(),
                     va="bottom", fontsize=7, color="0.35")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_comparison(path: Path, runs: dict, names, title: str) -> None:
    """One column per controller: configuration vs reference and inputs (paper fig. 3)."""
    plt = _pyplot()
    ctrls = list(runs)
    fig, axes = plt.subplots(2, len(ctrls), figsize=(4.2 * len(ctrls), 6.5), sharex=True,
                             sharey="row", squeeze=False)
    for c, name in enumerate(ctrls):
        s = runs[name]
        t = s["time"]
        for i, n in enumerate(names):
            line, = axes[0, c].plot(t, s["q"][:, i], label=n)
            axes[0, c].plot(t, s["q_d"][:, i], "--", color=line.get_color(), lw=1)
            axes[1, c].plot(t, s["tau"][:, i], label=n)
        axes[0, c].set_title(name)
        axes[1, c].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("q, q_d")
    axes[1, 0].set_ylabel("tau (N m)")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- sweeps
def plot_sweep_boxes(path: Path, rows, controllers, metrics) -> None:
    """One box plot per metric over the sweep's samples, a box per controller (finished,
    bounded runs with a value; the count of the others is written under each box)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 4.2), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        data, labels = [], []
        for controller in controllers:
            mine = [r for r in rows if r["controller"] == controller]
            values = [r[metric] for r in mine if r["status"] == "ok" and r["bounded"]
                      and r.get(metric) is not None]
            data.append(values or [np.nan])
            labels.append(f"{controller}\n({len(mine) - len(values)} none)")
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_title(metric, fontsize=9)
    fig.suptitle("sweep: per controller (none: failed, unbounded or never settled)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sweep_influence(path: Path, rows, key_x: str, key_y: str, controller: str) -> None:
    """``controller``'s RMSE over the two most influential varied parameters: successful runs
    coloured by RMSE, the others as red crosses."""
    plt = _pyplot()
    from ..core.sweep.stats import succeeded
    mine = [r for r in rows if r["controller"] == controller]
    good = [r for r in mine if succeeded(r) and r.get("rmse") is not None]
    bad = [r for r in mine if r not in good]
    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    if good:
        points = ax.scatter([r[key_x] for r in good], [r[key_y] for r in good],
                            c=[r["rmse"] for r in good], cmap="viridis", s=22)
        fig.colorbar(points, ax=ax, label="rmse")
    if bad:
        ax.scatter([r[key_x] for r in bad], [r[key_y] for r in bad], marker="x", color="red",
                   label="failed, unbounded or not settled")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel(key_x, fontsize=8)
    ax.set_ylabel(key_y, fontsize=8)
    ax.set_title(f"{controller}: rmse over the two most influential parameters", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_gain_grid(path: Path, points, keys, controller: str) -> None:
    """Medians over a gain grid of one or two keys: settling time (5 % band) and saturation
    fraction, as heat maps (two keys) or curves (one)."""
    plt = _pyplot()
    metrics = ("settling_5pct_s", "saturation_fraction", "rmse")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 4.0), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        values = np.array([p[metric] for p in points], dtype=float)
        values[~np.isfinite(values)] = np.nan          # never settled: blank cell
        if len(keys) == 1:
            ax.plot([p[keys[0]] for p in points], values, "o-")
            ax.set_xlabel(keys[0], fontsize=8)
        else:
            xs = sorted({p[keys[1]] for p in points})
            ys = sorted({p[keys[0]] for p in points})
            grid = np.full((len(ys), len(xs)), np.nan)
            for p, v in zip(points, values):
                grid[ys.index(p[keys[0]]), xs.index(p[keys[1]])] = v
            image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys], fontsize=7)
            ax.set_xlabel(keys[1], fontsize=8)
            ax.set_ylabel(keys[0], fontsize=8)
            fig.colorbar(image, ax=ax)
        ax.set_title(f"{metric} (median; blank: never)", fontsize=9)
    fig.suptitle(f"{controller} over the gain grid", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
