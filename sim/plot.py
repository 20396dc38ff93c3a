"""A PNG map of a simulated town: buildings, trees, the runs' trajectories, test regions, submaps."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from datasets.layout import load_submap, read_runs  # noqa: E402
from sim.town import Town  # noqa: E402
from sim.trajectory import Trajectory  # noqa: E402


def plot_town(town: Town, trajectories: list[Trajectory], dataset_dir: str | Path, out_png: str | Path,
              regions: list[dict] | None = None, insets: int = 3) -> Path:
    """Draw the town's map with each run's trajectory and ``insets`` submaps beside it.

    Args:
        town: the town the dataset was simulated in.
        trajectories: one per run, in run order.
        dataset_dir: the written dataset (submaps are read from it for the insets).
        out_png: the file to write.
        regions: test regions (northing, easting, half_width) to outline.
        insets: how many submaps (from the first run, spread along it) to draw.
    """
    runs = read_runs(dataset_dir)
    fig = plt.figure(figsize=(13, 9))
    ax = fig.add_axes((0.04, 0.06, 0.62, 0.9))
    for cx, cy, w, d, _ in town.buildings:
        ax.add_patch(Rectangle((cx - w / 2, cy - d / 2), w, d, color="0.65", lw=0))
    if town.trees:
        t = np.array(town.trees)
        ax.scatter(t[:, 0], t[:, 1], s=4, c="tab:green", lw=0, label="trees")
    colors = plt.cm.tab10(np.arange(len(trajectories)) % 10)
    for (name, submaps), traj, color in zip(runs.items(), trajectories, colors, strict=False):
        ax.plot(traj.xy[:, 0], traj.xy[:, 1], color=color, lw=max(3.5 - 1.0 * len(ax.lines), 1.0), label=name)
        ax.annotate("", xy=traj.xy[min(12, len(traj.xy) - 1)], xytext=traj.xy[0],
                    arrowprops={"arrowstyle": "->", "color": color, "lw": 2})
        e = np.array([m.easting for m in submaps])
        n = np.array([m.northing for m in submaps])
        ax.scatter(e, n, s=6, color=color, zorder=3)
    for reg in regions or []:
        h = reg["half_width"]
        ax.add_patch(Rectangle((reg["easting"] - h, reg["northing"] - h), 2 * h, 2 * h, fill=False,
                               ls="--", ec="crimson", lw=1.5))
    first = next(iter(runs.values()))
    picks = [first[int(k)] for k in np.linspace(0, len(first) - 1, insets + 2)[1:-1]]
    for k, m in enumerate(picks):
        ax.text(m.easting + 4, m.northing + 4, f"S{k + 1}", fontsize=11, weight="bold", zorder=5)
        ax.scatter([m.easting], [m.northing], s=60, marker="*", c="k", zorder=5)
        sub = fig.add_axes((0.70, 0.68 - k * 0.31, 0.27, 0.27))
        pts = load_submap(m)
        sub.scatter(pts[:, 0], pts[:, 1], s=0.4, c=pts[:, 2], cmap="viridis")
        sub.set_aspect("equal")
        sub.set_xticks([])
        sub.set_yticks([])
        head = "" if m.heading is None else f", heading {np.rad2deg(m.heading):.0f} deg"
        sub.set_title(f"S{k + 1}: submap {m.run}/{m.timestamp}{head}\n(vehicle frame, x forward)", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.set_title(f"simulated town (seed {town.seed}): {len(runs)} runs, "
                 f"{sum(len(v) for v in runs.values())} submaps; dashed: test regions")
    ax.legend(loc="upper right", fontsize=8, markerscale=2)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png
