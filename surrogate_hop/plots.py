"""Figures in the style of the paper's Figs. 4-7: terrain with ditches and
forbidden margins, hip path and footholds, and per-step apex speed, apex
total energy, leg angle and the braking and thrust forces."""
import numpy as np

from . import exact
from .terrain import EDGE_MARGIN


def run_figure(result, path):
    """Draw a run record (``RunResult.to_dict()``) to ``path`` (PNG), written whole."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = result if isinstance(result, dict) else result.to_dict()
    blocks = np.array(rec["terrain"]["blocks"])
    steps = rec["steps"]
    fig = plt.figure(figsize=(10, 9))
    gs = fig.add_gridspec(5, 1, height_ratios=[2.2, 1, 1, 1, 1], hspace=0.45)
    ax = fig.add_subplot(gs[0])
    floor = min(blocks[:, 2].min(), 0.0) - 0.3
    for xl, xr, h in blocks:
        ax.fill_between([xl, xr], [floor, floor], [h, h], color="0.7", lw=0)
        for edge in (xl, xr):  # the forbidden margins beside every edge
            lo, hi = (edge, edge + EDGE_MARGIN) if edge == xl else (edge - EDGE_MARGIN, edge)
            ax.plot([lo, hi], [h, h], color="tab:red", ls="--", lw=1.5)
    for s in steps:
        try:
            tr = exact.step_trajectory(s["apex"], s["control"], blocks)
            ax.plot(tr["x"], tr["y"], color="k", lw=1)
        except Exception:  # a failed step has no trajectory to draw
            pass
    feet = np.array([s["foothold"] for s in steps]) if steps else np.empty((0, 2))
    if feet.size:
        ax.plot(feet[:, 0], feet[:, 1], "o", color="saddlebrown", ms=5, label="footholds")
    ax.set_ylabel("y")
    ax.set_title(f"{rec['planner']} planner, horizon {rec['horizon']}: "
                 f"{len(steps)} steps, MCOT {rec['mcot']:.4f}, "
                 f"{'success' if rec['success'] else rec['status']}")
    top = max([s["apex"][2] for s in steps] + [float(blocks[:, 2].max()) + 1.0])
    ax.set_ylim(floor, top + 0.3)
    ax.set_xlim(min(0.0, blocks[0, 0]) - 0.3, rec["terrain"]["length"] + 1.0)
    k = np.arange(1, len(steps) + 1)
    # apex k comes before step k; the last point is the apex the run ends on
    apex = (np.array([s["apex"] for s in steps] + [steps[-1]["next_apex"]]) if steps
            else np.empty((0, 3)))
    ka = np.arange(1, apex.shape[0] + 1)
    ctrl = np.array([s["control"] for s in steps]) if steps else np.empty((0, 3))
    start = rec["start"]
    ground0 = float(blocks[0, 2])
    panels = [
        ("apex speed", ka, [(apex[:, 1], "k", None)], start["xd"]),
        ("apex energy", ka, [(0.5 * apex[:, 1] ** 2 + apex[:, 2], "k", None)],
         0.5 * start["xd"] ** 2 + start["y"] + ground0),
        ("leg angle [deg]", k, [(np.degrees(ctrl[:, 0]), "k", None)], None),
        ("force", k, [(ctrl[:, 1], "tab:blue", "braking Pb"),
                      (ctrl[:, 2], "tab:orange", "thrust Pt")], None),
    ]
    for row, (label, x, series, goal) in enumerate(panels, start=1):
        a = fig.add_subplot(gs[row])
        if goal is not None:   # the start value, which the run must end on
            a.axhline(goal, color="0.6", ls=":", lw=1)
        for values, color, name in series:
            a.plot(x, values, "o-", color=color, ms=3, label=name)
        a.set_ylabel(label)
        a.set_xlim(0.5, len(steps) + 1.5)
        if any(name for _, _, name in series):
            a.legend(loc="upper right", fontsize=8)
    a.set_xlabel("step")
    save_figure(fig, path, "run figure", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def save_figure(fig, path, what="figure", **kwargs):
    """``fig`` drawn in memory as PNG and written whole
    (``files.write_bytes_atomic``): ``path`` is its old self or the new
    figure, never a part of it."""
    import io

    from . import files
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", **kwargs)
    files.write_bytes_atomic(path, buffer.getvalue(), what)
