"""``soft-dosmc render``: stroboscopic 3D views of recorded runs (the paper's Fig. 5 layout).

    soft-dosmc render BAG_OR_RUN_DIR --scenario FILE --out DIR [--times 0,2,4 | --every S]
                      [--compare OTHER ...] [--snapshots N] [--animate gif|mp4] [--overwrite]

One panel per time window; in each, the arm's shape at ``--snapshots`` instants fading from
early (faint) to late (solid), and the reference shape at the window's last instant (dashed,
its tip starred). With ``--compare`` one row per run, the same windows and axes. Shapes are
the model's forward kinematics (:class:`soft_dosmc_ros.viz.ArmShapes`) of the ground truth
when the bag has it (simulated plant), else of the estimate, drawn in the mocap world
(``arm.base``). A run directory (``runs/dosmc``) means its ``bag/``.

Writes ``strobe.png`` and with ``--animate`` ``animation.gif`` (Pillow) or ``animation.mp4``
(needs ffmpeg on PATH).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

TRUTH, ESTIMATE, REFERENCE = ("/soft_arm/ground_truth/joint_states", "/soft_arm/joint_states",
                              "/soft_arm/reference")
_RUN_COLORS = ("#1f5fa8", "#c0501f", "#2f8f3a", "#7a3fa0", "#8c6d1f", "#1f8f8f")


# ------------------------------------------------------------------------------ loading

def bag_path(source: str | Path) -> Path:
    """The bag of ``source``: a bag directory or ``.mcap`` file, or a run directory holding
    ``bag/``."""
    path = Path(source)
    if path.is_file() or (path / "metadata.yaml").exists() or any(path.glob("*.mcap")):
        return path
    if (path / "bag").is_dir():
        return path / "bag"
    raise FileNotFoundError(f"{source}: neither a bag nor a run directory with a bag/ inside")


def run_label(source: str | Path) -> str:
    path = bag_path(source).resolve()
    return path.parent.name if path.name == "bag" else path.stem


def _hold(stamps: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The value with the latest stamp at or before each ``t`` (the first before any)."""
    i = np.searchsorted(stamps, t + 1e-6, side="right") - 1
    return values[np.clip(i, 0, len(stamps) - 1)]


def load_shape_run(source: str | Path, arm, label: str | None = None):
    """A :class:`~soft_dosmc_ros.viz.strobe.ShapeRun` from a bag: configuration from the
    ground truth (else the estimate), the reference held between its messages."""
    from ..bags import open_bag
    from ..bags.errors import BagError
    from ..viz.shapes import compose_configuration
    from ..viz.strobe import ShapeRun

    path = bag_path(source)
    names = list(arm.coordinate_names)
    with open_bag(path) as bag:
        topics = set(bag.topics)
        q_topic = TRUTH if TRUTH in topics else ESTIMATE
        if q_topic not in topics:
            raise BagError(f"bag '{path}': neither {TRUTH} nor {ESTIMATE} is recorded")
        series: dict[str, tuple[list, list, list]] = {q_topic: ([], [], []), REFERENCE: ([], [], [])}
        for raw, msg in bag.decoded([t for t in series if t in topics]):
            stamps, rows, msg_names = series[raw.topic]
            stamps.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
            rows.append(np.asarray(msg.position, dtype=float))
            if not msg_names:
                msg_names.extend(msg.name)
    t_q, rows_q, names_q = series[q_topic]
    if not t_q:
        raise BagError(f"bag '{path}': no message on {q_topic}")
    missing = [n for n in names if n not in names_q]
    if missing:
        raise BagError(f"bag '{path}', topic '{q_topic}': no joint names {missing} (the "
                       f"scenario's arm has {names}; wrong --scenario?)")
    order = np.argsort(t_q, kind="stable")
    time = np.asarray(t_q)[order]
    q = np.stack(rows_q)[order][:, [names_q.index(n) for n in names]]
    t_r, rows_r, names_r = series[REFERENCE]
    if t_r:
        r_order = np.argsort(t_r, kind="stable")
        ref = _hold(np.asarray(t_r)[r_order], np.stack(rows_r)[r_order], time)
        q_ref = compose_configuration(q, names, names_r, ref)
    else:
        ref, q_ref = None, q.copy()
    keep = np.isfinite(q).all(axis=1) & np.isfinite(q_ref).all(axis=1)
    return ShapeRun(label or run_label(source), time[keep] - time[keep][0], q[keep], q_ref[keep],
                    None if ref is None else ref[keep])


def shape_run_from_series(label: str, series: dict, full_names, controlled_names):
    """A :class:`ShapeRun` of an offline run (``RunResult.series``: ``q_full``, ``q_d``)."""
    from ..viz.shapes import compose_configuration
    from ..viz.strobe import ShapeRun
    q = np.asarray(series["q_full"], dtype=float)
    q_ref = compose_configuration(q, list(full_names), list(controlled_names), series["q_d"])
    t = np.asarray(series["time"], dtype=float)
    return ShapeRun(label, t - t[0], q, q_ref, np.asarray(series["q_d"], dtype=float))


# ------------------------------------------------------------------------------ drawing

def _to_world(points: np.ndarray, base_in_world: np.ndarray) -> np.ndarray:
    return points @ base_in_world[:3, :3].T + base_in_world[:3, 3]


def _limits(ax, lo: np.ndarray, hi: np.ndarray) -> float:
    """Axis limits around the drawn points: z (along the hanging arm) to scale, x and y
    around the lateral motion (magnified when the arm bends little); returns the lateral
    magnification against a to-scale box."""
    centre = (lo + hi) / 2.0
    half_z = max(float(hi[2] - lo[2]) / 2.0, 1e-3) * 1.05
    half_xy = max(float(np.max(hi[:2] - lo[:2])) / 2.0 * 1.15, 0.01)
    ax.set_xlim(centre[0] - half_xy, centre[0] + half_xy)
    ax.set_ylim(centre[1] - half_xy, centre[1] + half_xy)
    ax.set_zlim(centre[2] - half_z, centre[2] + half_z)
    ax.set_box_aspect((1.0, 1.0, 1.3))
    return (half_z / 1.3) / half_xy


def plot_strobe(path: Path, runs: Sequence, arm, panels: Sequence[tuple], *, snapshots: int = 6,
                title: str = "", points_per_segment: int = 16, dpi: int = 110) -> Path:
    """Draw the stroboscopic figure of ``runs`` (rows) over ``panels`` (columns) to ``path``."""
    from ..viz.shapes import ArmShapes
    from ..viz.strobe import fading_alphas, snapshot_indices
    from .report import _pyplot

    plt = _pyplot()
    shapes = ArmShapes(arm, points_per_segment)
    base = arm.base_in_world
    drawn = []          # per run, per panel: (world backbones (k, S, m, 3), alphas, reference)
    for run in runs:
        row = []
        for p, window in enumerate(panels):
            idx = snapshot_indices(run.time, window, snapshots,
                                   include_end=p == len(panels) - 1)
            if not len(idx):
                row.append(None)
                continue
            shape = shapes.sample(np.concatenate([run.q[idx], run.q_ref[idx[-1:]]]))
            world = _to_world(shape.backbone, base)
            row.append((world[:-1], fading_alphas(len(idx)), world[-1], run.time[idx]))
        drawn.append(row)
    every = [w for row in drawn for cell in row if cell is not None for w in (cell[0], cell[2])]
    if not every:
        raise ValueError("render: no sample of any run falls in the chosen windows")
    stacked = np.concatenate([w.reshape(-1, 3) for w in every])
    lo, hi = stacked.min(axis=0), stacked.max(axis=0)
    lo, hi = np.minimum(lo, base[:3, 3]), np.maximum(hi, base[:3, 3])

    n_rows, n_cols = len(runs), len(panels)
    height = 3.8 * n_rows + 0.9
    fig = plt.figure(figsize=(3.6 * n_cols + 0.4, height))
    for r, (run, row) in enumerate(zip(runs, drawn)):
        color = _RUN_COLORS[r % len(_RUN_COLORS)]
        for c, (window, cell) in enumerate(zip(panels, row)):
            ax = fig.add_subplot(n_rows, n_cols, r * n_cols + c + 1, projection="3d")
            ax.scatter(*base[:3, 3], marker="s", color="k", s=18)
            if cell is not None:
                backbones, alphas, reference, instants = cell
                for shape, alpha in zip(backbones, alphas):
                    line = np.concatenate(list(shape))          # segments end to end
                    ax.plot(line[:, 0], line[:, 1], line[:, 2], color=color, alpha=float(alpha),
                            lw=2.2)
                ref = np.concatenate(list(reference))
                ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "--", color="crimson", lw=1.4)
                ax.scatter(*ref[-1], marker="*", color="crimson", s=60)
            ax.view_init(elev=12, azim=-60)
            magnified = _limits(ax, lo, hi)
            ax.tick_params(labelsize=6)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.set_zlabel("z (m)", fontsize=7)
            end = "]" if c == n_cols - 1 else ")"
            ax.set_title((f"{run.label}\n" if c == 0 else "\n")
                         + f"t in [{window[0]:.3g}, {window[1]:.3g}{end} s", fontsize=8)
    scale = f"; x, y magnified {magnified:.1f}x" if magnified > 1.05 else ""
    fig.suptitle((title + "\n" if title else "") + "solid: arm, faint to dark = early to late; "
                 f"dashed/star: reference at the last instant{scale}", fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.95, bottom=0.05, top=1.0 - 0.75 / height,
                        wspace=0.12, hspace=0.18)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def write_animation(path: Path, runs: Sequence, arm, *, fps: float = 10.0,
                    points_per_segment: int = 12, title: str = "") -> Path:
    """An animation of ``runs`` side by side (one subplot each), ``fps`` frames per second
    of run time: GIF by Pillow, MP4 by ffmpeg (``path``'s suffix decides)."""
    from matplotlib import animation

    from ..viz.shapes import ArmShapes
    from .report import _pyplot

    plt = _pyplot()
    if path.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise FileNotFoundError("--animate mp4: ffmpeg is not on PATH (use --animate gif)")
    shapes = ArmShapes(arm, points_per_segment)
    base = arm.base_in_world
    t_end = min(run.time[-1] for run in runs)
    instants = np.arange(0.0, t_end + 1e-9, 1.0 / fps)
    frames = []
    for run in runs:
        idx = np.clip(np.searchsorted(run.time, instants + 1e-9, side="right") - 1, 0, None)
        sample = shapes.sample(np.concatenate([run.q[idx], run.q_ref[idx]]))
        world = _to_world(sample.backbone, base).reshape(2, len(idx), -1, 3)
        frames.append(world)
    stacked = np.concatenate([f.reshape(-1, 3) for f in frames] + [base[None, :3, 3]])
    lo, hi = stacked.min(axis=0), stacked.max(axis=0)
    fig = plt.figure(figsize=(3.6 * len(runs), 3.8))
    artists = []
    for r, run in enumerate(runs):
        ax = fig.add_subplot(1, len(runs), r + 1, projection="3d")
        ax.scatter(*base[:3, 3], marker="s", color="k", s=18)
        arm_line, = ax.plot([], [], [], color=_RUN_COLORS[r % len(_RUN_COLORS)], lw=2.5)
        ref_line, = ax.plot([], [], [], "--", color="crimson", lw=1.2)
        ax.view_init(elev=12, azim=-60)
        _limits(ax, lo, hi)
        ax.tick_params(labelsize=6)
        ax.set_title(run.label, fontsize=9)
        artists.append((arm_line, ref_line))
    clock = fig.suptitle("")

    def update(k):
        for (arm_line, ref_line), world in zip(artists, frames):
            for line, shape in ((arm_line, world[0, k]), (ref_line, world[1, k])):
                line.set_data_3d(shape[:, 0], shape[:, 1], shape[:, 2])
        clock.set_text(f"{title}  t = {instants[k]:.2f} s".strip())
        return []

    anim = animation.FuncAnimation(fig, update, frames=len(instants), blit=False)
    writer = animation.FFMpegWriter(fps=fps) if path.suffix == ".mp4" else \
        animation.PillowWriter(fps=fps)
    anim.save(str(path), writer=writer, dpi=80)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------ command

def render_command(source: str, scenario_path: str, out: str, *, times=None, every=None,
                   compare: Sequence[str] = (), snapshots: int = 6, animate: str | None = None,
                   fps: float = 10.0, overwrite: bool = False) -> int:
    from ..core.simulation.scenario import load_scenario
    from ..viz.strobe import windows
    from .report import prepare_out_dir

    scenario = load_scenario(scenario_path)
    sources = [source, *compare]
    runs = [load_shape_run(s, scenario.arm) for s in sources]
    labels = [r.label for r in runs]
    if len(set(labels)) != len(labels):     # two runs named alike: add their position
        runs = [type(r)(f"{r.label} ({i + 1})", r.time, r.q, r.q_ref, r.q_d)
                for i, r in enumerate(runs)]
    first = runs[0]
    panels = windows(first.time, first.q_d, times=times, every=every)
    out_dir = prepare_out_dir(out, overwrite)
    title = f"{scenario.name}: " + " vs ".join(r.label for r in runs)
    png = plot_strobe(out_dir / "strobe.png", runs, scenario.arm, panels, snapshots=snapshots,
                      title=title)
    written = [png.name]
    if animate:
        written.append(write_animation(out_dir / f"animation.{animate}", runs, scenario.arm,
                                       fps=fps, title=scenario.name).name)
    print(f"{len(runs)} run(s), {len(panels)} panel(s): "
          + ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in panels))
    print(f"wrote {out_dir}/" + ", ".join(written))
    return 0


def _time_list(text: str) -> list[float]:
    import argparse
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated seconds, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one time")
    return values


def add_parser(sub) -> None:
    p = sub.add_parser("render", help="stroboscopic 3D views of recorded runs (and an animation)")
    p.add_argument("source", metavar="BAG_OR_RUN_DIR")
    p.add_argument("--scenario", required=True, help="scenario parameter file of the run(s)")
    p.add_argument("--out", required=True, help="output directory")
    when = p.add_mutually_exclusive_group()
    when.add_argument("--times", type=_time_list, default=None,
                      help="window starts, s (comma-separated); default: the reference steps")
    when.add_argument("--every", type=float, default=None, help="one window every S seconds")
    p.add_argument("--compare", nargs="+", default=[], metavar="OTHER",
                   help="more bags or run directories, drawn as rows under the first")
    p.add_argument("--snapshots", type=int, default=6, help="shapes per panel (default 6)")
    p.add_argument("--animate", choices=("gif", "mp4"), default=None,
                   help="also write animation.gif (Pillow) or animation.mp4 (ffmpeg)")
    p.add_argument("--fps", type=float, default=10.0, help="animation frames per run second")
    p.add_argument("--overwrite", action="store_true")

    def run(args) -> int:
        from .bag_tools import _guarded
        return _guarded(lambda a: render_command(
            a.source, a.scenario, a.out, times=a.times, every=a.every, compare=a.compare,
            snapshots=a.snapshots, animate=a.animate, fps=a.fps, overwrite=a.overwrite),
            "source")(args)

    p.set_defaults(handler=run)


if __name__ == "__main__":   # pragma: no cover - `soft-dosmc render` is the entry point
    from .main import main
    sys.exit(main(["render", *sys.argv[1:]]))
