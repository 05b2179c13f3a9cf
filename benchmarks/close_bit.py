"""Is a close in mid-air nearly free to the critic?  ψ of each chosen action, close bit on and off.

docs/results.md 1j found policies trained with 3-step returns closing in mid-air at steps 0–2 and
re-opening, where 1-step ones descend first. This probe measures the critic's side of that choice.
For each test scene the saved model acts as it is evaluated (deterministic CEM) while the gripper
is open; at every such step it scores ψ (``Q2OptPolicy.score_actions``, what CEM maximises) of the
action CEM chose with the close bit set and with it cleared (terminate cleared, the motion the
same), and it notes the gripper's height above the bin floor (``state[2]``). The episode goes on
with the chosen action until the first close.

Per model it prints, by height band: how many open-gripper states, how often the chosen action
closes, the mean ψ(close) − ψ(no close) and how often it is positive. A critic that has learnt
what a close in mid-air costs scores it below the same motion without it there.

    python benchmarks/close_bit.py MODEL.zip [MODEL.zip ...] --scenes 20 --csv close_bit.csv
    python benchmarks/close_bit.py --csv close_bit.csv --plot close_bit.png   # from the csv alone
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from sb3_q2opt import Q2Opt

CLOSE, TERMINATE = 4, 5  # BinGrasp's binary action dimensions
#: height bands of the gripper above the bin floor (m): the upper ones are mid-air
BANDS = ((0.0, 0.05), (0.05, 0.10), (0.10, 0.20), (0.20, 1.0))


def with_close_bit(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(2, A): ``action`` with the close bit on, then off; terminate off in both."""
    pair = np.repeat(np.asarray(action, np.float32).reshape(1, -1), 2, axis=0)
    pair[:, TERMINATE] = low[TERMINATE]
    pair[0, CLOSE], pair[1, CLOSE] = high[CLOSE], low[CLOSE]
    return pair


def open_gripper_steps(model: Q2Opt, env: gym.Env, seed: int) -> list[dict[str, float]]:
    """The open-gripper states of one greedy episode up to its first close: height, whether the
    chosen action closes, ψ of the chosen motion with and without the close."""
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    rows = []
    for step in range(env.unwrapped.max_steps):
        if float(obs["state"][0]) >= 0.5:  # closed: the question is asked with the gripper open
            break
        action, _ = model.predict(obs, deterministic=True)
        action = np.asarray(action, np.float32).reshape(-1)
        psi = model.policy.score_actions(obs, with_close_bit(action, low, high))
        closes = bool(action[CLOSE] > 0.5 * (low[CLOSE] + high[CLOSE]))
        rows.append(
            {
                "scene_seed": seed,
                "step": step,
                "height": float(obs["state"][2]),
                "closes": int(closes),
                "psi_close": float(psi[0]),
                "psi_open": float(psi[1]),
            }
        )
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated or closes:
            break
    return rows


def summarise(rows: list[dict[str, float]]) -> list[tuple[str, int, float, float, float]]:
    """Per height band: (band, states, share that closes, mean ψ gap, share with gap > 0)."""
    out = []
    for lo, hi in BANDS:
        sel = [r for r in rows if lo <= r["height"] < hi]
        if not sel:
            continue
        gap = np.array([r["psi_close"] - r["psi_open"] for r in sel])
        closes = np.mean([r["closes"] for r in sel])
        out.append(
            (
                f"{lo:.2f}-{hi:.2f} m",
                len(sel),
                float(closes),
                float(gap.mean()),
                float(np.mean(gap > 0)),
            )
        )
    return out


def plot_gaps(csv_path: Path, png: Path) -> None:
    """ψ(close) − ψ(no close) against the gripper's height, one panel per model of the csv;
    filled dots: states where the chosen action closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    models = list(dict.fromkeys(r["model"] for r in rows))
    if not models:
        raise SystemExit(f"--plot: {csv_path} has no rows")
    fig, axes = plt.subplots(
        1, len(models), figsize=(3.2 * len(models), 3.0), sharey=True, squeeze=False
    )
    for ax, m in zip(axes[0], models, strict=True):
        sel = [r for r in rows if r["model"] == m]
        h = np.array([float(r["height"]) for r in sel]) * 100
        gap = np.array([float(r["psi_close"]) - float(r["psi_open"]) for r in sel])
        closes = np.array([r["closes"] == "1" for r in sel])
        ax.scatter(h[~closes], gap[~closes], s=12, facecolors="none", edgecolors="C0")
        ax.scatter(h[closes], gap[closes], s=12, color="C3", label="chosen action closes")
        ax.axhline(0.0, color="k", lw=0.6)
        parts = Path(m).parts
        ax.set_title(parts[-4] if len(parts) >= 4 else Path(m).stem, fontsize=9)
        ax.set_xlabel("gripper height above the floor (cm)")
    axes[0][0].set_ylabel("ψ(close) − ψ(no close)")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    print(f"wrote {png}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="*", help="saved Q2Opt models (.zip)")
    p.add_argument("--env", default="BinGrasp-v1")
    p.add_argument("--obs-mode", default="rgb_wrist_proprio")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--seed", type=int, default=50_000, help="first scene's reset seed")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--csv", type=Path, default=None, help="every scored state")
    p.add_argument("--plot", type=Path, default=None, help="with --csv: the gaps against height")
    args = p.parse_args()
    if args.plot and not args.csv:
        p.error("--plot needs --csv (it plots the csv; without models, an existing one)")
    if not args.models:
        if not (args.plot and args.csv.is_file()):
            p.error("give models to score, or --csv FILE --plot PNG to plot an existing csv")
        plot_gaps(args.csv, args.plot)
        return
    if args.scenes < 1:
        p.error("--scenes must be >= 1")
    if args.obs_mode == "rgb":
        p.error("--obs-mode rgb has no state vector (no gripper height or command)")
    torch.set_num_threads(args.threads)
    env = gym.make(
        args.env, image_size=args.image_size, obs_mode=args.obs_mode, object_split="test"
    )
    all_rows = []
    print(
        "model | height band | open-gripper states | chosen action closes | "
        "mean ψ(close) − ψ(no close) | share > 0"
    )
    for path in args.models:
        model = Q2Opt.load(path, device="cpu")
        rows = []
        for i in range(args.scenes):
            rows += open_gripper_steps(model, env, args.seed + i)
        for band, n, closes, gap, positive in summarise(rows):
            print(f"{path} | {band} | {n} | {closes:.2f} | {gap:+.4f} | {positive:.2f}", flush=True)
        all_rows += [{"model": path, **r} for r in rows]
    env.close()
    if args.csv and all_rows:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(all_rows[0]))
            writer.writeheader()
            writer.writerows(all_rows)
        if args.plot:
            plot_gaps(args.csv, args.plot)


if __name__ == "__main__":
    main()
