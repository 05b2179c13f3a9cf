"""Does the critic know *where* to close?  ψ and the true outcome on a grid of closes.

``close_anatomy.py`` found that a weak policy's holds sit ~1.5 cm further from the object's
centre than the strong one's, and that its critic learns to reject them (it re-opens) rather
than to make better ones. This probe asks the critic directly. For each test scene it lets the
saved model act (deterministic CEM, as evaluated) until the first step on which it closes the
gripper. At the state before that step it takes the model's own close action and shifts its x/y
displacement over a grid (``--offsets`` in cm, 5×5 by default: ±2 cm in 1 cm steps), with the
terminate bit set (close here, then the env lifts: the outcome is the grasp's, with nothing
between). For every cell it scores ψ(s, a) (``Q2OptPolicy.score_actions``, the quantity CEM
maximises, through the model's acting critic) and then *does* it: the scene is reset with the
same seed, the model's earlier actions replayed, and the cell's action executed; the env says
whether the grasp succeeded.

Per model it prints the grasp success of the model's own cell (the centre), of the cell with the
highest ψ, of the best cell (an oracle over the grid: what precision alone could give), the mean
over all cells (a random spot within ±2 cm), and the within-scene ROC AUC of ψ between cells that
grasped and cells that did not (scenes with both), with how often the replay reproduced the
recorded state exactly (pybullet's reset seed fixes the scene; it is checked, not assumed).

    python benchmarks/close_map.py MODEL.zip [MODEL.zip ...] --scenes 30 --csv cells.csv

About 30 s per scene on one core (25 replays).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from grasp_gym.policies import ScriptedGraspPolicy
from sb3_q2opt import Q2Opt

sys.path.insert(0, str(Path(__file__).parent))
from critic_probe import roc_auc  # noqa: E402

CLOSE, TERMINATE = 4, 5  # BinGrasp's binary action dimensions


def approach(act, env: gym.Env, seed: int) -> tuple[list[np.ndarray], object, np.ndarray] | None:
    """Act with ``act(obs, state) -> (action, state)`` from reset(seed) up to (not including) the
    first step that closes the open gripper: (the actions before it, the observation before it,
    the close action); None when the episode ends first."""
    obs, _ = env.reset(seed=seed)
    prefix: list[np.ndarray] = []
    state = None
    for _ in range(env.unwrapped.max_steps):
        action, state = act(obs, state)
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        gripper_open = float(obs["state"][0]) < 0.5 if isinstance(obs, dict) else True
        if action[CLOSE] > 0 and gripper_open:
            return prefix, obs, action
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return None
        prefix.append(action)
    return None


#: --two-step: after the cell's move, close where the gripper is and lift
CLOSE_IN_PLACE = np.array([0, 0, 0, 0, 1, 1], np.float32)
#: the same close without the terminate bit (the scripted data's close; the lift comes next)
CLOSE_THEN_DECIDE = np.array([0, 0, 0, 0, 1, -1], np.float32)


def replay_and_close(
    env: gym.Env,
    seed: int,
    prefix: list[np.ndarray],
    action: np.ndarray,
    expect: object,
    two_step: bool = False,
) -> tuple[bool, bool, object]:
    """(grasp succeeded, the replayed state equals ``expect``, the observation after the cell's
    move or None) for one cell's action; ``two_step``: the action moves, then
    :data:`CLOSE_IN_PLACE`."""
    obs, _ = env.reset(seed=seed)
    for a in prefix:
        obs, *_ = env.step(a)
    if isinstance(obs, dict):
        same = all(np.array_equal(obs[k], expect[k]) for k in expect)
    else:
        same = np.array_equal(obs, expect)
    after = None
    if two_step:
        after, _, terminated, _, _ = env.step(action)
        if terminated:  # the step budget ran out on the move
            return False, same, after
        action = CLOSE_IN_PLACE
    _, _, terminated, _, info = env.step(action)
    assert terminated  # the terminate bit is set
    return bool(info["is_success"]), same, after


def cell_actions(
    action: np.ndarray, offsets_cm: list[float], max_translation: float, two_step: bool = False
) -> np.ndarray:
    """The close action with its x/y displacement shifted by every (dx, dy) of the grid, the
    terminate bit on (``two_step``: both bits off, a move); (C, A), the unshifted one in the
    middle of the list."""
    cells = []
    for dx in offsets_cm:
        for dy in offsets_cm:
            a = action.copy()
            a[0] = np.clip(a[0] + dx / 100 / max_translation, -1, 1)
            a[1] = np.clip(a[1] + dy / 100 / max_translation, -1, 1)
            a[TERMINATE] = -1.0 if two_step else 1.0
            if two_step:
                a[CLOSE] = -1.0
            cells.append(a)
    return np.stack(cells)


def collect_scenes(env: gym.Env, act, args: argparse.Namespace) -> dict[str, Any]:
    """Every scene's close state, grid of close actions and their true outcomes (by replay)."""
    max_translation = env.unwrapped.robot_config.max_translation
    keys = ("seed", "step", "obs", "cells", "success", "exact", "after")
    scenes: dict[str, list] = {k: [] for k in keys}
    never = 0
    for i in range(args.scenes):
        seed = args.seed + i
        found = approach(act, env, seed)
        if found is None:
            never += 1
            continue
        prefix, obs, action = found
        two = getattr(args, "two_step", False)
        cells = cell_actions(action, args.offsets, max_translation, two)
        outcome = [replay_and_close(env, seed, prefix, a, obs, two) for a in cells]
        scenes["seed"].append(seed)
        scenes["step"].append(len(prefix))
        scenes["obs"].append(obs)
        scenes["cells"].append(cells)
        scenes["success"].append(np.array([ok for ok, _, _ in outcome]))
        scenes["exact"].append(np.mean([same for _, same, _ in outcome]))
        if two:  # the observations after each cell's move, stacked
            after = [o for _, _, o in outcome]
            scenes["after"].append({k: np.stack([o[k] for o in after]) for k in after[0]})
        print(
            f"  scene {seed}: closes at step {len(prefix)}, cells that grasp "
            f"{int(scenes['success'][-1].sum())}/{len(cells)}",
            flush=True,
        )
    scenes["never"] = never
    return scenes


def save_scenes(path: Path, scenes: dict[str, Any]) -> None:
    obs = scenes["obs"]
    arrays = {f"obs_{k}": np.stack([o[k] for o in obs]) for k in obs[0]}
    if scenes["after"]:
        after = scenes["after"]
        arrays.update({f"after_{k}": np.stack([o[k] for o in after]) for k in after[0]})
    np.savez_compressed(
        path,
        **arrays,
        **{k: np.asarray(scenes[k]) for k in ("seed", "step", "cells", "success", "exact")},
        never=scenes["never"],
    )


def load_scenes(path: Path) -> dict[str, Any]:
    data = np.load(path)
    keys = [k[4:] for k in data.files if k.startswith("obs_")]
    n = len(data["seed"])
    scenes = {k: list(data[k]) for k in ("seed", "step", "cells", "success", "exact")}
    scenes["obs"] = [{k: data[f"obs_{k}"][i] for k in keys} for i in range(n)]
    after = [k[6:] for k in data.files if k.startswith("after_")]
    scenes["after"] = [{k: data[f"after_{k}"][i] for k in after} for i in range(n)] if after else []
    scenes["never"] = int(data["never"])
    return scenes


def score_scenes(
    model: Q2Opt, scenes: dict[str, Any], name: str, writer: csv.DictWriter | None, offsets: list
) -> dict[str, Any]:
    """ψ of every cell, and what picking by ψ would grasp, over the scenes."""
    centre = len(offsets) ** 2 // 2
    own, top, best, mean, aucs, corr = [], [], [], [], [], []
    after: dict[str, tuple[list, list]] = {"lift": ([], []), "decide": ([], [])}
    for i, obs in enumerate(scenes["obs"]):
        psi = model.policy.score_actions(obs, scenes["cells"][i])
        if scenes["after"]:  # ψ of closing in place, from each cell's view after its move
            outcome_ = np.asarray(scenes["success"][i], dtype=bool)
            for kind, act in (("lift", CLOSE_IN_PLACE), ("decide", CLOSE_THEN_DECIDE)):
                psi_after = model.policy.score_actions(scenes["after"][i], act)[:, 0]
                top_after, aucs_after = after[kind]
                top_after.append(outcome_[int(np.argmax(psi_after))])
                if outcome_.any() and not outcome_.all():
                    aucs_after.append(roc_auc(psi_after[outcome_], psi_after[~outcome_]))
        outcome = np.asarray(scenes["success"][i], dtype=bool)
        own.append(outcome[centre])
        top.append(outcome[int(np.argmax(psi))])
        best.append(outcome.any())
        mean.append(outcome.mean())
        if outcome.any() and not outcome.all():
            aucs.append(roc_auc(psi[outcome], psi[~outcome]))
            corr.append(np.corrcoef(psi, outcome)[0, 1])
        if writer is not None:
            for c, (p_c, ok) in enumerate(zip(psi, outcome, strict=True)):
                writer.writerow(
                    {
                        "model": name,
                        "scene_seed": int(scenes["seed"][i]),
                        "close_step": int(scenes["step"][i]),
                        "dx_cm": offsets[c // len(offsets)],
                        "dy_cm": offsets[c % len(offsets)],
                        "psi": round(float(p_c), 5),
                        "success": int(ok),
                    }
                )

    def avg(xs: list) -> float:
        return float(np.mean(xs)) if xs else float("nan")

    return {
        "model": name,
        "scenes": len(scenes["obs"]),
        "never_closed": scenes["never"],
        "own": avg(own),
        "argmax_psi": avg(top),
        "best_cell": avg(best),
        "mean_cell": avg(mean),
        "auc": avg(aucs),
        "corr": avg(corr),
        "mixed_scenes": len(aucs),
        "replay_exact": avg(scenes["exact"]),
        **{f"argmax_psi_after_{k}": avg(v[0]) for k, v in after.items()},
        **{f"auc_after_{k}": avg(v[1]) for k, v in after.items()},
    }


def scenes_have_views(rows: list[dict]) -> bool:
    return any(not np.isnan(r.get("auc_after_lift", float("nan"))) for r in rows)


def classifier_on_views(scenes: dict[str, Any], args: argparse.Namespace) -> None:
    """Take the critic out: close_probe.py's supervised classifier (trunk + linear, BCE) trained
    on the close views of ``--classifier``'s episodes (image ``--classifier-view``, the step
    before each episode's last, label = success), scored on each cell's view after its move."""
    from close_probe import fit_classifier
    from critic_probe import split_episodes

    from sb3_q2opt import datasets

    key = args.classifier_view
    episodes = list(datasets.load(args.classifier, data_path=args.data_path).iterate_episodes())
    train, test = split_episodes(episodes, 0.25, 0)

    def views(eps: list) -> tuple[np.ndarray, np.ndarray]:
        x, y = [], []
        for ep in eps:
            t = len(ep.rewards) - 2
            if t >= 0:
                x.append(np.asarray(ep.observations[key][t]).transpose(2, 0, 1))
                y.append(float(ep.rewards[-1] > 0.5))
        return np.stack(x), np.asarray(y, dtype=np.float32)

    def on_eval(epoch: int, score) -> None:
        aucs, top = [], []
        for i in range(len(scenes["obs"])):
            s = score(scenes["after"][i][key].transpose(0, 3, 1, 2))
            ok = np.asarray(scenes["success"][i], dtype=bool)
            top.append(ok[int(np.argmax(s))])
            if ok.any() and not ok.all():
                aucs.append(roc_auc(s[ok], s[~ok]))
        print(
            f"classifier ({key}) epoch {epoch}: argmax cell {np.mean(top):.2f}, "
            f"within-scene AUC {np.mean(aucs):.3f} ({len(aucs)} scenes)",
            flush=True,
        )

    print(f"\nclassifier on {args.classifier}'s {key} close views:", flush=True)
    for epoch, loss, _train_auc, auc_test in fit_classifier(
        views(train), views(test), "nature", args.classifier_epochs, on_eval=on_eval
    ):
        print(
            f"  epoch {epoch}: loss {loss:.3f}, its own held-out closes AUC {auc_test:.3f}",
            flush=True,
        )


def plot_maps(csv_path: Path, png: Path, n_scenes: int = 4) -> None:
    """ψ (colour) and the true outcome (dots: grasped) over the grid, for the first scenes of the
    csv whose cells are mixed, one row per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    models = list(dict.fromkeys(r["model"] for r in rows))
    by = {}
    for r in rows:
        by.setdefault((r["model"], r["scene_seed"]), []).append(r)
    seeds = list(dict.fromkeys(r["scene_seed"] for r in rows))
    mixed = [
        s
        for s in seeds
        if 0 < sum(int(r["success"]) for r in by[(models[0], s)]) < len(by[(models[0], s)])
    ][:n_scenes]
    if not mixed:
        print("--plot: no scene with both outcomes among the cells")
        return
    offsets = sorted({float(r["dx_cm"]) for r in rows})
    k = len(offsets)
    fig, axes = plt.subplots(
        len(models), len(mixed), figsize=(2.3 * len(mixed), 2.3 * len(models)), squeeze=False
    )
    for i, m in enumerate(models):
        for j, s in enumerate(mixed):
            cells = by[(m, s)]
            psi = np.array([float(r["psi"]) for r in cells]).reshape(k, k)
            ok = np.array([int(r["success"]) for r in cells]).reshape(k, k)
            ax = axes[i, j]
            ax.imshow(psi.T, origin="lower", cmap="viridis", extent=(-0.5, k - 0.5, -0.5, k - 0.5))
            ys, xs = np.nonzero(ok.T)
            ax.scatter(xs, ys, s=30, c="white", edgecolors="black", label="grasps")
            best = np.unravel_index(np.argmax(psi), psi.shape)
            ax.scatter([best[0]], [best[1]], s=120, marker="x", c="red", label="argmax ψ")
            ax.set_xticks(range(k), [f"{o:g}" for o in offsets], fontsize=7)
            ax.set_yticks(range(k), [f"{o:g}" for o in offsets], fontsize=7)
            if i == len(models) - 1:
                ax.set_xlabel("dx (cm)", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{Path(m).parent.parent.parent.name}\ndy (cm)", fontsize=7)
            if i == 0:
                ax.set_title(f"scene {s}", fontsize=8)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.suptitle("ψ over the close grid (colour; per panel), cells that grasp (dots)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    print(f"wrote {png}")


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("models", nargs="*", help="saved Q2Opt models (.zip)")
    p.add_argument("--env", default="BinGrasp-v1")
    p.add_argument("--obs-mode", default="rgb_wrist_proprio")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--scenes", type=int, default=30)
    p.add_argument("--seed", type=int, default=50_000, help="first scene's reset seed")
    p.add_argument(
        "--offsets", type=float, nargs="+", default=[-2, -1, 0, 1, 2], help="grid offsets, cm"
    )
    p.add_argument(
        "--approach",
        choices=("model", "scripted"),
        default="model",
        help="whose close states: each model's own (its first close), or the scripted policy's "
        "(the same states and outcomes for every model: a fixed test bed for critics)",
    )
    p.add_argument(
        "--scenes-cache",
        type=Path,
        default=None,
        help="--approach scripted: keep the scenes and outcomes here (.npz), reuse them if present",
    )
    p.add_argument(
        "--two-step",
        action="store_true",
        help="each cell moves (gripper open), then closes in place and lifts: ψ ranks the moves, "
        "and ψ of the close from each cell's new view ranks them too",
    )
    p.add_argument(
        "--classifier",
        metavar="DATASET",
        default=None,
        help="with --two-step scripted scenes: also train close_probe.py's classifier on this "
        "dataset's close views and rank the cells' views with it (no critic involved)",
    )
    p.add_argument("--classifier-view", default="wrist", help="image key for --classifier")
    p.add_argument("--classifier-epochs", type=int, default=20)
    p.add_argument("--data-path", default="runs/probe_cache", help="datasets root of --classifier")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--csv", type=Path, default=None, help="every cell's ψ and outcome")
    p.add_argument("--plot", type=Path, default=None, help="with --csv: ψ maps of a few scenes")
    args = p.parse_args()
    if args.scenes < 1:
        p.error(f"--scenes must be >= 1, got {args.scenes}")
    if args.plot and not args.csv:
        p.error("--plot needs --csv FILE (the maps are drawn from its rows)")
    if len(args.offsets) % 2 == 0 or args.offsets[len(args.offsets) // 2] != 0:
        p.error(f"--offsets must be an odd list with 0 in the middle, got {args.offsets}")
    torch.set_num_threads(args.threads)
    writer, fh = None, None
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        fh = open(args.csv, "w", newline="")  # noqa: SIM115 - closed below
        fields = ["model", "scene_seed", "close_step", "dx_cm", "dy_cm", "psi", "success"]
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
    env = gym.make(
        args.env, image_size=args.image_size, obs_mode=args.obs_mode, object_split="test"
    )
    rows = []
    shared = None
    if args.approach == "scripted":  # the same scenes and outcomes for every model
        if args.scenes_cache and args.scenes_cache.is_file():
            shared = load_scenes(args.scenes_cache)
            print(f"scripted close states: {args.scenes_cache} ({len(shared['obs'])} scenes)")
        else:
            scripted = ScriptedGraspPolicy(env, seed=args.seed)
            print("scripted close states:", flush=True)
            shared = collect_scenes(env, lambda o, st: scripted.predict(o, st), args)
            if args.scenes_cache:
                args.scenes_cache.parent.mkdir(parents=True, exist_ok=True)
                save_scenes(args.scenes_cache, shared)
    for path in args.models:
        print(f"{path}:", flush=True)
        model = Q2Opt.load(path, device="cpu")
        if shared is None:
            scenes = collect_scenes(
                env, lambda o, st, m=model: (m.predict(o, deterministic=True)[0], st), args
            )
        else:
            scenes = shared
        rows.append(score_scenes(model, scenes, path, writer, args.offsets))
    env.close()
    if fh is not None:
        fh.close()
    if args.plot:
        plot_maps(args.csv, args.plot)
    print(
        f"\napproach: {args.approach}\nmodel | scenes (never closed) | own close | argmax-ψ cell | "
        "best cell | mean cell | within-scene AUC / correlation (mixed scenes) | replay exact"
    )
    for r in rows:
        print(
            f"{r['model']} | {r['scenes']} ({r['never_closed']}) | {r['own']:.2f} | "
            f"{r['argmax_psi']:.2f} | {r['best_cell']:.2f} | {r['mean_cell']:.2f} | "
            f"{r['auc']:.3f} / {r['corr']:.3f} ({r['mixed_scenes']}) | {r['replay_exact']:.2f}"
        )
    if scenes_have_views(rows):
        print("\n--two-step: ranking the cells by ψ(view after the move, close in place)")
        print("model | close and lift: argmax-ψ cell, AUC | close, then decide: argmax-ψ cell, AUC")
        for r in rows:
            print(
                f"{r['model']} | {r['argmax_psi_after_lift']:.2f}, {r['auc_after_lift']:.3f} | "
                f"{r['argmax_psi_after_decide']:.2f}, {r['auc_after_decide']:.3f}"
            )
    if args.classifier:
        if shared is None or not shared["after"]:
            raise SystemExit("--classifier needs --approach scripted --two-step (or its cache)")
        classifier_on_views(shared, args)


if __name__ == "__main__":
    main()
