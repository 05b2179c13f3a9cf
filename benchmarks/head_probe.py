"""Does the critic's output depend on its input at all?  Layer by layer, on held-out states.

Trains a QT-Opt critic on Monte Carlo returns of a cached scripted dataset (as
``critic_probe.py --targets mc``) and prints, every ``--eval-every`` gradient steps, how much each
stage of the critic varies *across held-out states* (std over samples, mean over units), how
many units are alive anywhere, and the held-out AUC of ψ at the final transitions. A stage whose
std is ~0 while the one before it varies erases the input: the critic then outputs the same
value for every state (an AUC of exactly 0.5 with equal ψ).

    python benchmarks/critic_probe.py --episodes 2000 --obs-mode rgb --steps 1 --targets mc
    python benchmarks/head_probe.py --norm layer      # the default head (Linear → LayerNorm → ReLU)
    python benchmarks/head_probe.py --norm none
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

import grasp_gym  # noqa: F401 - registers BinGrasp
from sb3_q2opt import Q2Opt, datasets

sys.path.insert(0, str(Path(__file__).parent))
import critic_probe as cp  # noqa: E402 - the probe's dataset helpers


def stages(model: Q2Opt, obs: th.Tensor, actions: np.ndarray) -> dict[str, th.Tensor]:
    """The critic's activations for these states and actions, stage by stage."""
    c = model.policy.critic
    scaled = model.policy.canonical(model.policy.scale_action(actions[:, 0, :]))
    acts = th.as_tensor(scaled).float()[:, None, :]
    with th.no_grad():
        feats = c.extract_features(obs, c.features_extractor)
        emb = c.state_proj(feats)
        x0 = th.relu(emb.unsqueeze(1) + c.action_proj(acts))
        x1 = c.mlp(x0)
        x2 = c.last(x1)
        out = c.out(x2)
    return {
        "image+state features": feats,
        "state embedding": emb,
        "state+action": x0,
        "mlp": x1,
        "last": x2,
        "output": out,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", default="probe/bingrasp_v1_rgb_64px_scripted2000_s0-v0")
    p.add_argument("--cache", default="runs/probe_cache")
    p.add_argument("--obs-mode", default="rgb")
    p.add_argument("--episodes", type=int, default=600, help="of the dataset, 75%% train")
    p.add_argument("--norm", choices=("layer", "none"), default="layer")
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--eval-every", type=int, default=250)
    args = p.parse_args()
    th.set_num_threads(1)
    episodes = list(datasets.load(args.dataset, data_path=args.cache).iterate_episodes())
    train, test = cp.split_episodes(episodes[: args.episodes], 0.25, 0)
    env = gym.make("BinGrasp-v1", image_size=64, obs_mode=args.obs_mode)
    policy = "MultiInputPolicy" if args.obs_mode != "rgb" else "CnnPolicy"
    model = Q2Opt(
        policy,
        env,
        variant="qtopt",
        seed=0,
        buffer_size=40_000,
        learning_starts=0,
        learning_rate=args.learning_rate,
        policy_kwargs={"norm": args.norm},
    )
    model.set_logger(configure(None, []))
    cp.fill_buffer(model, train, monte_carlo=True)
    final = cp.probe_points(test, 0)
    obs = (
        model.env.transpose_observations(final[0])
        if hasattr(model.env, "transpose_observations")
        else final[0]
    )
    obs = (
        th.as_tensor(obs)
        if not isinstance(obs, dict)
        else {k: th.as_tensor(v) for k, v in obs.items()}
    )
    print(
        f"{args.obs_mode}, norm={args.norm}, Adam {args.learning_rate:g}: {len(train)} train / "
        f"{len(test)} held-out episodes, Monte Carlo targets"
    )
    done = 0
    while True:
        s = cp.score(model, final)
        print(
            f"{done:5d} steps | final AUC {s['auc']:.3f} (ψ {s['psi_success']:.4f} vs "
            f"{s['psi_failure']:.4f})"
        )
        for name, x in stages(model, obs, final[1]).items():
            flat = x.reshape(x.shape[0], -1)
            alive = int((flat.abs().sum(0) > 0).sum())
            print(
                f"      {name:22s} std over states {flat.std(0).mean().item():.5f}  "
                f"units alive {alive}/{flat.shape[1]}"
            )
        if done >= args.steps:
            break
        model.train(gradient_steps=args.eval_every, batch_size=model.batch_size)
        done += args.eval_every


if __name__ == "__main__":
    main()
