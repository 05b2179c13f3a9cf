"""Critic probe: does a critic trained on scripted data tell a held grasp from an empty close?

The cheapest test of what the online runs need first. It records a scripted BinGrasp dataset once
(cached under ``--cache``, a Minari dataset made by ``sb3_q2opt.datasets.collect``), splits its
episodes into train (75%) and held-out (25%), puts the train transitions into a ``Q2Opt`` model's
replay buffer and runs the project's own ``Q2Opt.train`` (full TD training on every transition:
CEM targets on θ̄2, θ̄1's values, the variant's loss) for ``--steps`` gradient steps. Every
``--eval-every`` steps it scores the held-out episodes with the critic's ψ
(``Q2OptPolicy.score_actions``, the quantity CEM maximises):

- **final**: the last transition (the scripted policy's terminate, gripper closed): ψ of the
  episodes that lifted an object vs. those that did not, and the ROC AUC of ψ between them;
- **close**: one step earlier (the close command), where only the image and the state before the
  close tell whether it will hold.

With ``--rollouts N`` it also lets the greedy (deterministic CEM) policy of each scored critic act
for N episodes on the train objects: what the policy would do if exploration handed over to it
then (success, episode length, how often it closes on nothing and then re-opens).

    python benchmarks/critic_probe.py --variants qtopt q2r q2f --steps 1000
    python benchmarks/critic_probe.py --variants q2r --set kappa=1 learning_rate=1e-3

A few minutes per variant on one CPU core at 64×64 (500 episodes, 1000 steps).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from scipy.stats import rankdata
from stable_baselines3.common.logger import configure

import grasp_gym  # noqa: F401  (registers BinGrasp-v0 / -v1)
from q2opt.evaluation import evaluate, regrasp_after_empty_close, success_rate
from q2opt.recipe import parse_settings
from sb3_q2opt import Q2Opt, datasets


def roc_auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting 1/2 (Mann-Whitney U)."""
    if len(positive) == 0 or len(negative) == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([positive, negative]))
    u = ranks[: len(positive)].sum() - len(positive) * (len(positive) + 1) / 2
    return float(u / (len(positive) * len(negative)))


def _dataset(args: argparse.Namespace, env_kwargs: dict[str, Any]):
    name = f"{args.env.lower().replace('-', '_')}_{args.obs_mode}_{args.image_size}px"
    eps = f"_eps{round(100 * args.epsilon)}" if args.epsilon else ""
    if env_kwargs.get("camera") is not None:
        key = json.dumps(env_kwargs["camera"], sort_keys=True).encode()
        name += f"_cam{hashlib.sha1(key).hexdigest()[:8]}"
    dataset_id = f"probe/{name}_scripted{args.episodes}{eps}_s{args.seed}-v0"
    try:
        return datasets.load(dataset_id, data_path=args.cache)
    except datasets.DatasetError:
        pass
    return datasets.collect(
        args.env,
        env_kwargs=env_kwargs,
        policy="scripted",
        epsilon=args.epsilon,
        episodes=args.episodes,
        dataset_id=dataset_id,
        workers=args.workers,
        seed=args.seed,
        data_path=args.cache,
        progress_bar=False,
    )


def _at(obs: Any, index: np.ndarray | int) -> Any:
    if isinstance(obs, dict):
        return {k: np.asarray(v)[index] for k, v in obs.items()}
    return np.asarray(obs)[index]


def _stack(items: list[Any]) -> Any:
    if isinstance(items[0], dict):
        return {k: np.stack([x[k] for x in items]) for k in items[0]}
    return np.stack(items)


def split_episodes(episodes: list[Any], held_out: float, seed: int) -> tuple[list, list]:
    """A seeded split of the episodes into (train, held-out)."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_test = max(2, int(round(held_out * len(episodes))))
    return [episodes[i] for i in order[n_test:]], [episodes[i] for i in order[:n_test]]


def fill_buffer(
    model: Q2Opt,
    episodes: list[Any],
    monte_carlo: bool = False,
    close_only: bool = False,
    close_monte_carlo: bool = False,
) -> int:
    """Add every transition of ``episodes`` to ``model.replay_buffer``, actions as Q2Opt stores
    them (scaled, binary dimensions ±1).

    With ``monte_carlo`` each transition's reward is its discounted return to the episode's end
    and every transition is terminal: the critic then regresses on Monte Carlo returns
    (supervised, no bootstrapping) -- what the observation can tell at best with this data.
    With ``close_only`` (implies ``monte_carlo``) only each episode's close (its second-to-last
    transition) goes in: the critic's network on ``close_probe.py``'s classifier task.
    With ``close_monte_carlo`` every transition goes in with its TD target except each episode's
    close, which carries its return as a terminal reward: does an exact target at the close
    alone make TD rank the close views?
    """
    monte_carlo = monte_carlo or close_only
    # the model's env transposes images to channels-first (VecTransposeImage), as its buffer holds
    transpose = getattr(model.env, "transpose_observations", lambda obs: obs)
    n = 0
    for ep in episodes:
        actions = model.policy.canonical(model.policy.scale_action(np.asarray(ep.actions)))
        rewards = np.asarray(ep.rewards, dtype=np.float64)
        returns = np.zeros_like(rewards)
        running = 0.0
        for t in reversed(range(len(rewards))):
            running = rewards[t] + model.gamma * running
            returns[t] = running
        close = len(ep.rewards) - 2
        if monte_carlo:
            rewards = returns
        elif close_monte_carlo and close >= 0:
            rewards = rewards.copy()
            rewards[close] = returns[close]
        for t in range(len(ep.rewards)):
            if close_only and t != close:
                continue
            done = monte_carlo or bool(ep.terminations[t] or ep.truncations[t])
            done = done or (close_monte_carlo and t == close)
            model.replay_buffer.add(
                transpose(_stack([_at(ep.observations, t)])),
                transpose(_stack([_at(ep.observations, t + 1)])),
                actions[t : t + 1],
                np.array([rewards[t]], dtype=np.float32),
                np.array([done]),
                [{"teacher": True}],  # scripted episodes (for n_steps_on="teacher")
            )
            n += 1
    return n


def probe_points(episodes: list[Any], back: int) -> tuple[Any, np.ndarray, np.ndarray]:
    """(observations, actions (B, 1, A), success) of each episode's transition ``back`` steps
    before its end (0: the final one); episodes shorter than that are skipped."""
    obs, acts, success = [], [], []
    for ep in episodes:
        t = len(ep.rewards) - 1 - back
        if t < 0:
            continue
        obs.append(_at(ep.observations, t))
        acts.append(np.asarray(ep.actions)[t])
        success.append(bool(ep.rewards[-1] > 0.5))
    return _stack(obs), np.stack(acts)[:, None, :], np.asarray(success)


def score(model: Q2Opt, points: tuple[Any, np.ndarray, np.ndarray]) -> dict[str, float]:
    """Held-out AUC and mean ψ of successful vs failed episodes at these transitions."""
    obs, acts, success = points
    psi = model.policy.score_actions(obs, acts)[:, 0]
    return {
        "auc": roc_auc(psi[success], psi[~success]),
        "psi_success": float(psi[success].mean()) if success.any() else float("nan"),
        "psi_failure": float(psi[~success].mean()) if (~success).any() else float("nan"),
    }


def run_probe(
    variant: str,
    settings: dict[str, Any],
    env: gym.Env,
    train: list[Any],
    test: list[Any],
    steps: int,
    eval_every: int,
    seed: int,
    rollouts: int = 0,
    monte_carlo: bool = False,
    save: Path | None = None,
    close_only: bool = False,
    close_monte_carlo: bool = False,
    close_share: float = 0.0,
) -> list[dict[str, Any]]:
    """Train one critic on ``train`` and score it on ``test`` every ``eval_every`` steps; with
    ``save`` the model after each evaluation is saved as ``save/<variant>_<steps>.zip`` (for
    ``close_map.py --approach scripted``). With ``close_share`` a share of every batch comes
    from each training episode's close (its second-to-last transition, the close this probe
    scores): ``switch_share`` with ``switch_rows="before_end"``."""
    policy = (
        "MultiInputPolicy" if isinstance(env.observation_space, gym.spaces.Dict) else "CnnPolicy"
    )
    n_transitions = sum(len(ep.rewards) for ep in train)
    if close_share:  # the library's rows one backup from the outcome, marked as they go in
        settings = {**settings, "switch_share": close_share, "switch_rows": "before_end"}
    model = Q2Opt(
        policy,
        env,
        variant=variant,
        seed=seed,
        **{"buffer_size": n_transitions + 2, "learning_starts": 0, **settings},
    )
    model.set_logger(configure(None, []))
    fill_buffer(model, train, monte_carlo, close_only, close_monte_carlo)
    final, close = probe_points(test, 0), probe_points(test, 1)
    seen = probe_points(train[: len(test)], 1)  # the close on train episodes: fitted at all?
    rows, done, start = [], 0, time.perf_counter()
    while done < steps:
        chunk = min(eval_every, steps - done)
        model.train(gradient_steps=chunk, batch_size=model.batch_size)
        done += chunk
        f, c, s = score(model, final), score(model, close), score(model, seen)
        rows.append(
            {
                "variant": variant,
                "steps": done,
                **{f"final_{k}": v for k, v in f.items()},
                **{f"close_{k}": v for k, v in c.items()},
                "train_close_auc": s["auc"],
                "train_s": round(time.perf_counter() - start, 1),
            }
        )
        r = rows[-1]
        if save is not None:
            save.mkdir(parents=True, exist_ok=True)
            model.save(save / f"{variant}_{done}.zip")
        if rollouts:
            episodes = evaluate(model, env, rollouts, seed=10_000 + seed)
            empty, regrasp = regrasp_after_empty_close(episodes)
            r.update(
                greedy_success=success_rate(episodes),
                greedy_length=float(np.mean([len(ep) for ep in episodes])),
                greedy_empty_close=empty,
                greedy_regrasp=regrasp,
            )
        final_txt = f"AUC {r['final_auc']:.3f} ψ {r['final_psi_success']:.3f} vs "
        final_txt += f"{r['final_psi_failure']:.3f}"
        close_txt = f"AUC {r['close_auc']:.3f} ψ {r['close_psi_success']:.3f} vs "
        close_txt += f"{r['close_psi_failure']:.3f}"
        greedy = ""
        if rollouts:
            greedy = (
                f" | greedy success {r['greedy_success']:.2f}, length {r['greedy_length']:.1f}, "
                f"empty close {r['greedy_empty_close']:.2f} / re-open {r['greedy_regrasp']:.2f}"
            )
        print(
            f"{variant:6s} {done:6d} steps | final {final_txt} | close {close_txt} "
            f"(train episodes' close AUC {r['train_close_auc']:.3f}){greedy} | "
            f"{r['train_s']:.0f} s",
            flush=True,
        )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="BinGrasp-v1")
    p.add_argument("--variants", nargs="+", default=["qtopt", "q2r", "q2f"])
    p.add_argument("--steps", type=int, default=1000, help="gradient steps per critic")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--episodes", type=int, default=500, help="scripted episodes recorded")
    p.add_argument(
        "--epsilon", type=float, default=0.0, help="scripted policy's share of random actions"
    )
    p.add_argument("--held-out", type=float, default=0.25)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--obs-mode", default="rgb_proprio")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Q2Opt settings")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="processes recording the dataset")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--cache", default="runs/probe_cache", help="where the dataset is kept")
    p.add_argument("--rollouts", type=int, default=0, help="greedy episodes per evaluation")
    p.add_argument("--out", default=None, help="write the rows as json here")
    p.add_argument(
        "--save",
        type=Path,
        default=None,
        help="save each scored critic as DIR/<variant>_<steps>.zip",
    )
    p.add_argument(
        "--targets",
        choices=("td", "mc", "mc-close", "td-mc-close"),
        default="td",
        help="td: Q2Opt's Bellman targets; mc: regress on Monte Carlo returns (supervised); "
        "mc-close: the same on each episode's close transition only (the classifier's task); "
        "td-mc-close: TD everywhere but at each close, which regresses on its return",
    )
    p.add_argument(
        "--close-share",
        type=float,
        default=0.0,
        help="share of every batch drawn from the training episodes' second-to-last "
        "transitions (the close scored here): --set switch_share=P switch_rows=before_end; "
        "switch_rows=all draws from the gripper's switches, last_on from each episode's "
        "last close",
    )
    p.add_argument(
        "--camera",
        type=json.loads,
        default=None,
        help="another fixed view: Camera fields as JSON, e.g. '{\"fov\": 34}'",
    )
    args = p.parse_args()
    th.set_num_threads(args.threads)
    env_kwargs = {"image_size": args.image_size, "obs_mode": args.obs_mode}
    if args.camera is not None:
        env_kwargs["camera"] = args.camera
    episodes = list(_dataset(args, env_kwargs).iterate_episodes())
    train, test = split_episodes(episodes, args.held_out, args.seed)
    rate = np.mean([ep.rewards[-1] > 0.5 for ep in episodes])
    settings = parse_settings(args.set)
    print(
        f"{args.env} {args.obs_mode} {args.image_size}px: {len(episodes)} scripted episodes "
        f"(epsilon {args.epsilon:g}) "
        f"(success {rate:.2f}), {len(train)} train / {len(test)} held out; settings {settings}; "
        f"targets {args.targets}"
    )
    env = gym.make(args.env, **env_kwargs)
    rows = []
    for variant in args.variants:
        rows += run_probe(
            variant,
            settings,
            env,
            train,
            test,
            args.steps,
            args.eval_every,
            args.seed,
            args.rollouts,
            args.targets == "mc",
            args.save,
            args.targets == "mc-close",
            args.targets == "td-mc-close",
            args.close_share,
        )
    env.close()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"settings": settings, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
