"""How good is the policy that the online phase starts from?  Offline steps on a scripted
dataset, then the greedy policy on unseen objects, after each of several step counts.

A probe for issue 11: under the wrist + scripted-data protocol (docs/results.md 1e/1f) seeds of
one setting end 0.26-0.60 after 1000 offline and 10 000 online steps. If the 1000 offline steps
leave a weak critic, the online phase starts from a policy that mostly closes on nothing and its
own data decides where it goes; more offline steps on the same data would then start every seed
higher. This trains one model per seed on the dataset alone (``Q2Opt.learn_offline``, the same
targets and losses as online) and scores it after every ``--checkpoints`` count of gradient
steps on ``learn_bingrasp.py``'s test episodes (reset seeds seed + 2, ...), acting through θ̄1
and θ, beside the scripted policy on the same episodes.

    python benchmarks/offline_start.py \
        --pretrain probe/bingrasp_v1_rgb_wrist_proprio_64px_scripted2000_eps20_s0-v0 \
        --data-path runs/probe_cache --obs-mode rgb_wrist_proprio --seeds 0 1 \
        --checkpoints 1000 2000 4000 8000 --set kappa=1.0 learning_rate=0.001 target_lag=100

Prints one line per (seed, checkpoint); ``--out DIR`` also keeps each checkpoint's model and a
csv of the lines.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import gymnasium as gym
import torch

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.evaluation import (
    acting_through,
    evaluate,
    regrasp_after_empty_close,
    scripted_success,
    success_rate,
)
from q2opt.recipe import parse_settings
from sb3_q2opt import Q2Opt, datasets

FIELDS = (
    "variant",
    "seed",
    "offline_steps",
    "critic",
    "test_success",
    "scripted",
    "empty_close",
    "regrasp",
    "mean_length",
    "train_s",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pretrain", required=True, help="a Minari dataset id")
    parser.add_argument("--data-path", default=None, help="datasets root of --pretrain")
    parser.add_argument("--env", default="BinGrasp-v1")
    parser.add_argument("--obs-mode", default="rgb_wrist_proprio")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--variant", default="qtopt")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[1000, 2000, 4000, 8000])
    parser.add_argument("--episodes", type=int, default=100, help="test episodes per checkpoint")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Q2Opt settings")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="keep models and a csv here")
    args = parser.parse_args()
    checkpoints = sorted(set(args.checkpoints))
    if checkpoints[0] < 1:
        parser.error(f"--checkpoints: expected integers >= 1, got {checkpoints[0]}")
    torch.set_num_threads(args.threads)
    kwargs = {"image_size": args.image_size, "obs_mode": args.obs_mode}
    train_env = gym.make(args.env, object_split="train", **kwargs)
    test_env = gym.make(args.env, object_split="test", **kwargs)
    ds = datasets.load(args.pretrain, data_path=args.data_path)
    out = Path(args.out) if args.out else None
    rows = []
    if out:
        out.mkdir(parents=True, exist_ok=True)
    print(" | ".join(FIELDS), flush=True)
    for seed in args.seeds:
        scripted = scripted_success(test_env, args.episodes, seed + 2)
        model = Q2Opt(
            "CnnPolicy" if args.obs_mode == "rgb" else "MultiInputPolicy",
            train_env,
            variant=args.variant,
            seed=seed,
            **parse_settings(args.set),
        )
        done, wall = 0, 0.0
        for n in checkpoints:
            t0 = time.time()
            model.learn_offline(ds, n - done)
            done, wall = n, wall + time.time() - t0  # training time only, not the tests
            if out:
                model.save(out / f"{args.variant}_s{seed}_{n}.zip")
            acting = model.policy.cem_config.acting_critic
            for critic in (acting, "online" if acting == "average" else "average"):
                with acting_through(model, critic):
                    eps = evaluate(model, test_env, args.episodes, seed + 2)
                empty, regrasp = regrasp_after_empty_close(eps)
                row = {
                    "variant": args.variant,
                    "seed": seed,
                    "offline_steps": n,
                    "critic": {"online": "θ", "average": "θ̄1"}[critic],
                    "test_success": f"{success_rate(eps):.2f}",
                    "scripted": f"{scripted:.2f}",
                    "empty_close": f"{empty:.2f}",
                    "regrasp": f"{regrasp:.2f}",
                    "mean_length": f"{sum(len(e) for e in eps) / len(eps):.1f}",
                    "train_s": f"{wall:.0f}",
                }
                rows.append(row)
                print(" | ".join(str(row[k]) for k in FIELDS), flush=True)
    if out:
        with open(out / "offline_start.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
    for e in (train_env, test_env):
        e.close()


if __name__ == "__main__":
    main()
