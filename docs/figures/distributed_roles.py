"""Draw docs/img/distributed_roles.png: the paper's Figure 1 as the Ray actors of
sb3_q2opt.distributed (python docs/figures/distributed_roles.py)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

BOXES = {
    "collectors": (
        0.02,
        0.62,
        "CollectorActor × K\n(paper: agents)\nenv + CPU critic,\nscripted → ε-greedy CEM",
    ),
    "replay": (
        0.36,
        0.62,
        "ReplayActor\n(paper: replay buffer)\nframes once, dedup,\nsamples-per-insert limiter",
    ),
    "database": (0.36, -0.36, "episode database\n(Minari, crash-safe)\nthe replay's durable copy"),
    "updaters": (0.70, 0.62, "UpdaterActor × M\n(paper: Bellman updaters)\nCEM on θ̄2, value on θ̄1"),
    "learner": (
        0.70,
        0.12,
        "LearnerActor\n(paper: training workers)\nAdam step, Polyak θ̄1,\nθ̄2 every target_lag",
    ),
    "store": (
        0.02,
        0.12,
        "WeightStoreActor\n(paper: parameter server)\nθ, θ̄1, θ̄2 by value,\nwith a version",
    ),
}
ARROWS = [
    ("collectors", "replay", "whole episodes"),
    ("replay", "database", "every episode,\nbefore the ack"),
    ("replay", "updaters", "batch (ref)"),
    ("updaters", "learner", "labelled batch (ref)"),
    ("learner", "store", "weights every weight_sync_steps"),
    ("store", "collectors", "θ (pulled\nwhen newer)"),
]
W, H = 0.27, 0.24


def main() -> None:
    fig, ax = plt.subplots(figsize=(10, 5.2))
    ax.set_axis_off()
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.4, 1.0)
    centres = {}
    for name, (x, y, text) in BOXES.items():
        ax.add_patch(
            FancyBboxPatch((x, y), W, H, boxstyle="round,pad=0.01", fc="#eef3fb", ec="#3b5b92")
        )
        ax.text(x + W / 2, y + H / 2, text, ha="center", va="center", fontsize=9)
        centres[name] = (x + W / 2, y + H / 2)
    for a, b, label in ARROWS:
        (xa, ya), (xb, yb) = centres[a], centres[b]
        dx, dy = xb - xa, yb - ya
        start = (
            xa + 0.5 * W * (dx > 0.01) - 0.5 * W * (dx < -0.01),
            ya + 0.5 * H * (dy > 0.01) - 0.5 * H * (dy < -0.01),
        )
        end = (
            xb - 0.5 * W * (dx > 0.01) + 0.5 * W * (dx < -0.01),
            yb - 0.5 * H * (dy > 0.01) + 0.5 * H * (dy < -0.01),
        )
        ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=14, color="#444"))
        vertical = abs(dx) < 0.01
        x_label = (start[0] + end[0]) / 2 + (0.07 if vertical else 0.0)
        y_label = start[1] + 0.7 * (end[1] - start[1]) if vertical else start[1] + 0.035
        ax.text(x_label, y_label, label, ha="center", va="center", fontsize=8, color="#333")
    ax.text(
        0.5,
        0.97,
        "the driver (DistributedQ2Opt.learn) holds references only: counts, restarts, checkpoints",
        ha="center",
        fontsize=9,
        style="italic",
    )
    out = Path(__file__).resolve().parents[1] / "img" / "distributed_roles.png"
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(out.relative_to(Path.cwd()) if out.is_relative_to(Path.cwd()) else out)


if __name__ == "__main__":
    main()
