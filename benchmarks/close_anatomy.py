"""Where does a policy close, and why do its episodes fail?  Privileged facts at every close.

A probe for issue 11: the weak seeds of the wrist + scripted-data protocol close on nothing in
0.6-0.8 of their test episodes (docs/results.md 1e/1f). Either they close where nothing is (the
*where* of the grasp: far from every object, or in mid-air) or they close next to an object and
miss it (the *judgement* of the close). This runs each saved model (and the scripted policy) on
``learn_bingrasp.py``'s unseen-object test episodes (reset seeds model seed + 2, ...) and, at
every step that closes an open gripper, reads what the simulator knows: the horizontal distance
from the tool centre point to the nearest object centre and the height above the bin floor.
Prints per policy: success; failed episodes by kind (never closed / every close on nothing /
held something, then opened again / held to the end and lost it in the lift), the share of
episodes that failed on the step budget (the rest of the failures stopped by themselves); and
the closes: how many, share on nothing, share in mid-air (above 5 cm), median distance of closes
that held and of closes on nothing.

    python benchmarks/close_anatomy.py --obs-mode rgb_wrist_proprio runs/.../qtopt/model.zip ...

``--csv`` keeps the rows (with each model's seed and env steps); ``--plot`` draws success and
the share lost in the lift against each model's env steps, one line per seed: give it the
checkpoints of runs (``learn_bingrasp.py --checkpoint-freq``) to see when the close is learned.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym.envs.bin_grasp import BIN_FLOOR_Z
from q2opt.evaluation import EMPTY_CLOSURE, GRIPPER_DIM, TERMINATE_DIM, evaluate, success_rate
from sb3_q2opt import Q2Opt
from sb3_q2opt.protocol import make_named_policy

#: The suffix of a ``--stop-on-hold`` row's policy name.
STOP_ON_HOLD = ", stop on hold"

#: A close above this height (m above the bin floor) cannot reach a resting object.
MID_AIR = 0.05


class CloseFacts(gym.Wrapper):
    """Adds ``info["close"] = (distance_m, height_m)`` to every step whose action closes an open
    gripper (read before the step moves anything)."""

    def step(self, action: Any):
        base = self.env.unwrapped
        facts = None
        if np.asarray(action).reshape(-1)[GRIPPER_DIM] > 0 and not base.robot.closed:
            tcp = base.robot.tcp()
            centres = np.array([base.sim.base_pose(n)[0] for n in base.object_names])
            d = np.linalg.norm(centres[:, :2] - tcp[:2], axis=1) if len(centres) else [np.inf]
            height = float(tcp[2]) - BIN_FLOOR_Z  # as the state's height
            facts = (float(np.min(d)), height)
        obs, reward, terminated, truncated, info = self.env.step(action)
        if facts is not None:
            info = {**info, "close": facts}
        return obs, reward, terminated, truncated, info


class StopOnHold:
    """A policy's own actions, except that once the fingers hold something (the state's gripper
    command is closed and its measured closure is below :data:`EMPTY_CLOSURE`) it stops at once:
    no move, gripper closed, terminate. A probe of whether a policy's holds are good and its
    later moves lose them."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic=True):
        action, state = self.policy.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic
        )
        command, closure = np.asarray(obs["state"])[:2]
        if command > 0.5 and closure < EMPTY_CLOSURE:
            action = np.array(action, dtype=np.float32, copy=True)
            action[:4], action[GRIPPER_DIM], action[TERMINATE_DIM] = 0.0, 1.0, 1.0
        return action, state


def anatomy(episodes: list) -> dict[str, float]:
    """Failure kinds and close statistics of finished episodes (see the module docstring)."""
    kinds = {
        "never closed": 0,
        "closed only on nothing": 0,
        "held, re-opened": 0,
        "held to the end, lost": 0,
    }
    held_d, empty_d, heights, n_empty, out_of_steps = [], [], [], 0, 0
    after = {True: ([], []), False: ([], [])}  # success: (steps, mean |xy| after the last hold)
    for ep in episodes:
        closes, last_held = [], None
        for t, info in enumerate(ep.infos[1:]):
            if "close" in info:
                d, h = info["close"]
                empty = info.get("finger_closure", 0.0) > EMPTY_CLOSURE
                closes.append(empty)
                last_held = last_held if empty else t
                heights.append(h)
                (empty_d if empty else held_d).append(d)
                n_empty += empty
        actions = np.asarray(ep.actions)
        kept = last_held is not None and not (actions[last_held + 1 :, GRIPPER_DIM] <= 0).any()
        if kept:  # held to the end: what the policy did with it, by outcome
            moves = actions[last_held + 1 :, :2]
            after[bool(ep.success)][0].append(len(moves))
            after[bool(ep.success)][1].append(
                np.linalg.norm(moves, axis=1).mean() if len(moves) else 0.0
            )
        if ep.success:
            continue
        out_of_steps += bool(actions[-1, TERMINATE_DIM] <= 0)  # ended without its own stop
        if not closes:
            kinds["never closed"] += 1
        elif all(closes):
            kinds["closed only on nothing"] += 1
        elif not kept:
            kinds["held, re-opened"] += 1  # let go of what it held
        else:
            kinds["held to the end, lost"] += 1  # closed at the end: slipped out in the lift
    n = len(episodes)
    n_closes = len(heights)
    return {
        "success": success_rate(episodes),
        **{k: v / n for k, v in kinds.items()},
        "failed, out of steps": out_of_steps / n,
        "closes per episode": n_closes / n,
        "on nothing": n_empty / n_closes if n_closes else float("nan"),
        "mid-air": float(np.mean(np.array(heights) > MID_AIR)) if n_closes else float("nan"),
        "distance held (cm)": float(np.median(held_d)) * 100 if held_d else float("nan"),
        "distance on nothing (cm)": float(np.median(empty_d)) * 100 if empty_d else float("nan"),
        **{
            f"steps after the hold, {name}": _mean(after[ok][0])
            for ok, name in ((True, "success"), (False, "lost"))
        },
        **{
            f"|xy| after the hold, {name}": _mean(after[ok][1])
            for ok, name in ((True, "success"), (False, "lost"))
        },
    }


def _mean(values: list) -> float:
    return float(np.mean(values)) if values else float("nan")


def write_csv(rows: list[tuple[dict[str, Any], dict[str, float]]], path: Path) -> None:
    """One line per policy: its name, seed, env steps (empty for the scripted policy), then
    :func:`anatomy`'s values."""
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0][1]) if rows else []
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["policy", "seed", "env_steps", *keys])
        for meta, row in rows:
            steps = "" if meta["env_steps"] is None else meta["env_steps"]
            w.writerow([meta["policy"], meta["seed"], steps, *(f"{row[k]:.4f}" for k in keys)])


def read_csv(path: Path) -> list[tuple[dict[str, Any], dict[str, float]]]:
    """Rows as :func:`write_csv` wrote them."""
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            steps = r.pop("env_steps")
            meta = {
                "policy": r.pop("policy"),
                "seed": int(r.pop("seed")),
                "env_steps": int(steps) if steps else None,
            }
            rows.append((meta, {k: float(v) for k, v in r.items()}))
    return rows


def plot_by_steps(rows: list[tuple[dict[str, Any], dict[str, float]]], path: Path) -> None:
    """Success and the share of episodes lost in the lift against each model's env steps, one
    line per seed (models of one run), the scripted policy's mean as a dashed line; the
    ``--stop-on-hold`` rows are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("success", "test success"), ("held to the end, lost", "held to the end, lost"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=100)
    rows = [(m, r) for m, r in rows if not m["policy"].endswith(STOP_ON_HOLD)]
    scripted = [r for m, r in rows if m["env_steps"] is None]
    by_seed: dict[int, list[tuple[int, dict[str, float]]]] = {}
    for meta, row in rows:
        if meta["env_steps"] is not None:
            by_seed.setdefault(meta["seed"], []).append((meta["env_steps"], row))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for seed, points in sorted(by_seed.items()):
            points.sort(key=lambda p: p[0])
            ax.plot([p[0] for p in points], [p[1][key] for p in points], "o-", label=f"seed {seed}")
        if scripted:
            mean = float(np.mean([r[key] for r in scripted]))
            ax.axhline(mean, color="gray", ls="--", label=f"scripted ({mean:.2f})")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env steps of the model (online)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="*", help="saved Q2Opt models (.zip)")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_wrist_proprio")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument(
        "--scripted-seeds",
        type=int,
        nargs="*",
        default=[0, 1],
        help="the scripted policy on the test episodes of these model seeds (none: no scripted "
        "rows; give the models first)",
    )
    parser.add_argument(
        "--acting-critic", choices=["online", "average"], help="default: each model's own"
    )
    parser.add_argument(
        "--stop-on-hold",
        action="store_true",
        help="also run each model stopping at once whenever it holds something (StopOnHold)",
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--csv", type=Path, default=None, help="also write the rows here")
    parser.add_argument(
        "--plot", type=Path, default=None, help="png: success and lost-in-the-lift vs env steps"
    )
    parser.add_argument(
        "--from-csv",
        type=Path,
        nargs="+",
        default=None,
        help="run nothing: merge the rows of earlier --csv files (into --csv, --plot)",
    )
    args = parser.parse_args()
    if args.from_csv:
        if args.models:
            parser.error("--from-csv runs nothing: give models or --from-csv, not both")
        merged = [row for path in args.from_csv for row in read_csv(path)]
        seen, rows = set(), []
        for meta, row in merged:  # the scripted rows of several files: once each
            key = (meta["policy"], meta["seed"], meta["env_steps"])
            if key not in seen:
                seen.add(key)
                rows.append((meta, row))
        if args.csv:
            write_csv(rows, args.csv)
        if args.plot:
            plot_by_steps(rows, args.plot)
        print(f"{len(rows)} rows from {len(args.from_csv)} files")
        return
    if args.stop_on_hold and args.obs_mode == "rgb":
        parser.error("--stop-on-hold reads the gripper state: it needs an obs mode with a state")
    torch.set_num_threads(args.threads)
    env = CloseFacts(
        gym.make(args.env, image_size=args.image_size, obs_mode=args.obs_mode, object_split="test")
    )
    rows = []
    for seed in args.scripted_seeds:
        policy = make_named_policy(env, "scripted", seed + 2)
        name = f"scripted (seed {seed}'s episodes)"
        rows.append(
            (
                {"policy": name, "seed": seed, "env_steps": None},
                anatomy(evaluate(policy, env, args.episodes, seed + 2)),
            )
        )
    for path in args.models:
        overrides = {"acting_critic": args.acting_critic} if args.acting_critic else {}
        model = Q2Opt.load(path, device="cpu", **overrides)
        seed = (model.seed or 0) + 2
        meta = {"policy": path, "seed": model.seed or 0, "env_steps": int(model.num_timesteps)}
        rows.append((meta, anatomy(evaluate(model, env, args.episodes, seed))))
        print(f"{path} ({meta['env_steps']} env steps): success {rows[-1][1]['success']:.2f}")
        if args.stop_on_hold:
            rows.append(
                (
                    {**meta, "policy": path + STOP_ON_HOLD},
                    anatomy(evaluate(StopOnHold(model), env, args.episodes, seed)),
                )
            )
    keys = list(rows[0][1]) if rows else []
    print("policy | " + " | ".join(keys))
    for meta, row in rows:
        print(meta["policy"] + " | " + " | ".join(f"{row[k]:.2f}" for k in keys), flush=True)
    env.close()
    if args.csv:
        write_csv(rows, args.csv)
    if args.plot:
        plot_by_steps(rows, args.plot)


if __name__ == "__main__":
    main()
