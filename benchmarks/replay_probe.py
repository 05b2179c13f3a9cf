"""Does a critic judge the policy's own grasps in episodes it was not trained on?

``stop_probe.py`` found an online critic exact on the grasps in its replay (AUC 0.91-1.00) and
poor on fresh ones (0.57-0.67): it memorises. This probe asks which settings make a critic
generalise, in minutes and without an env rollout. It takes a run's replay buffer
(``learn_bingrasp.py --keep-replay``, or a checkpoint's), cuts it into episodes in the order
they entered, holds out a random share of the online episodes (the newest ``--online``
transitions; everything older, the warm start, always trains), trains a *fresh* critic with
``Q2Opt.train`` on the rest for ``--steps`` gradient steps with the given settings, and every
``--eval-every`` steps prints the AUC of ψ (``policy.score_actions``, the value CEM maximises)
for rewarded against unrewarded terminal transitions:

- ``held out``: the held-out episodes' last transitions, and among them the ``close and stop``
  ones (a close and a stop in one action, two thirds of a Q2F-Opt policy's episodes) -- the
  policy's own grasps in states the critic has not seen;
- ``fit``: the same number of training episodes' last transitions -- what it memorised.

A setting that raises the held-out AUC without waiting for the fit to reach 1 is one that
generalises. ``--targets final`` trains on the terminal transitions alone (a supervised
classifier through the critic's network and loss; no bootstrapping), which asks the same of
the network alone. ``--keep F`` trains on a share F of the online episodes that are not held
out (the same held-out ones; 0: the warm start alone): how the held-out AUC grows with the
policy's own grasps; ``--keep-warm F`` alike for the warm start's scripted episodes (how it
grows with distinct scripted grasps), and ``--extra ID`` adds every episode of a Minari
dataset (e.g. more scripted ones) to the training set. ``--blank KEY`` zeroes an observation
(e.g. ``image``, the shoulder view) in training and scoring.

    python benchmarks/replay_probe.py runs/s24/tf2_s0/q2f/replay_buffer.pkl --steps 4000 \
        --set learning_rate=3e-4 --csv runs/s25/probe_lr3e-4.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.save_util import load_from_pkl

import grasp_gym  # noqa: F401 - registers BinGrasp-v1
from q2opt.recipe import parse_settings
from sb3_q2opt import Q2Opt, datasets
from sb3_q2opt.offline import warm_start

sys.path.insert(0, str(Path(__file__).parent))
from stop_probe import auc, stop_group  # noqa: E402


def episodes_of(buffer: Any) -> list[np.ndarray]:
    """The row indices of each complete episode in an SB3 replay ``buffer``, oldest first (a
    full buffer's oldest, cut episode is dropped; an episode still running at the end too)."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    order = (np.arange(n) + (buffer.pos if buffer.full else 0)) % max(n, 1)
    ends = np.flatnonzero(buffer.dones[order, 0] > 0.5)
    episodes, start = [], 0
    for end in ends:
        episodes.append(order[start : end + 1])
        start = end + 1
    return episodes[1:] if buffer.full else episodes


def split(
    episodes: list[np.ndarray],
    online: int,
    held_out: float,
    seed: int,
    keep: float = 1.0,
    keep_warm: float = 1.0,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(train, held out): a random ``held_out`` share of the episodes among the newest
    ``online`` transitions is held out; every other episode trains, except that only a random
    ``keep`` share of the online ones that are not held out does (fewer distinct grasps), and
    only a random ``keep_warm`` share of the older ones (the warm start)."""
    lengths = np.array([len(ep) for ep in episodes])
    newest = np.cumsum(lengths[::-1])[::-1] <= online  # episode lies within the newest rows
    candidates = np.flatnonzero(newest)
    rng = np.random.default_rng(seed)
    out = set(rng.choice(candidates, int(round(held_out * len(candidates))), replace=False))
    if not out:
        raise ValueError(
            f"replay_probe: no episode to hold out among the newest {online} transitions "
            f"of {int(lengths.sum())} (--online / --held-out)"
        )
    rest = np.array([i for i in candidates if i not in out], dtype=int)
    dropped = set(rng.choice(rest, int(round((1.0 - keep) * len(rest))), replace=False))
    warm = np.flatnonzero(~newest)
    # a second generator: the held-out and online draws stay those of keep_warm=1
    warm_rng = np.random.default_rng([seed, 1])
    dropped |= set(warm_rng.choice(warm, int(round((1.0 - keep_warm) * len(warm))), replace=False))
    train = [ep for i, ep in enumerate(episodes) if i not in out and i not in dropped]
    return train, [episodes[i] for i in sorted(out)]


def _rows(buffer: Any, index: np.ndarray, next_obs: bool = False) -> dict[str, np.ndarray]:
    src = buffer.next_observations if next_obs else buffer.observations
    return {k: v[index, 0] for k, v in src.items()}


def fresh_critic(
    env: gym.Env,
    buffer: Any,
    train: list[np.ndarray],
    variant: str,
    settings: dict,
    seed: int,
    final_only: bool = False,
    extra: Any = None,
) -> Q2Opt:
    """A new ``Q2Opt`` whose replay holds the ``train`` episodes' transitions of ``buffer`` (with
    ``final_only`` their last transitions alone), and then every transition of the Minari
    dataset ``extra`` if one is given."""
    if extra is not None and final_only:
        raise ValueError("replay_probe: --extra trains on whole episodes (not --targets final)")
    rows = np.concatenate([ep[-1:] if final_only else ep for ep in train] or [[]]).astype(int)
    if not len(rows) and extra is None:
        raise ValueError("replay_probe: nothing to train on (--keep 0 --keep-warm 0, no --extra)")
    room = len(rows) + 2 + (extra.total_steps if extra is not None else 0)
    model = Q2Opt(
        "MultiInputPolicy",
        env,
        variant=variant,
        seed=seed,
        **{"buffer_size": room, "learning_starts": 0, **settings},
    )
    model.set_logger(configure(None, []))
    spaces = model.replay_buffer.observations
    for key, arr in buffer.observations.items():
        if key not in spaces or spaces[key].shape[2:] != arr.shape[2:]:
            raise ValueError(
                f"replay_probe: the replay's observation {key!r} {arr.shape[2:]} does not match "
                f"the env's ({env.spec.id if env.spec else env}, --image-size / --obs-mode)"
            )
    for i in rows:
        model.replay_buffer.add(
            _rows(buffer, i[None]),
            _rows(buffer, i[None], next_obs=True),
            buffer.actions[i],
            buffer.rewards[i],
            buffer.dones[i] > 0.5,
            [{"TimeLimit.truncated": bool(buffer.timeouts[i, 0] > 0.5)}],
        )
    if extra is not None:
        warm_start(model, extra, gradient_steps=0, teacher=False)
    return model


def final_rows(buffer: Any, episodes: list[np.ndarray]) -> np.ndarray:
    """Each episode's last row where the policy stopped (not the step budget)."""
    last = np.array([ep[-1] for ep in episodes], dtype=int)
    return last[buffer.timeouts[last, 0] < 0.5]


def score(model: Q2Opt, buffer: Any, rows: np.ndarray) -> dict[str, float]:
    """AUC and mean ψ of rewarded vs unrewarded ``rows``, all of them and the close-and-stops."""
    chunks = [rows[i : i + 64] for i in range(0, len(rows), 64)]
    if not chunks:  # e.g. no fit rows when only --extra's episodes train
        nan = float("nan")
        keys = ("success", "auc", "psi_won", "psi_lost", "close_stop_success", "close_stop_psi")
        return {"n": 0, "close_stop_n": 0, "close_stop_auc": nan, **dict.fromkeys(keys, nan)}
    psi = np.concatenate(
        [model.policy.score_actions(_rows(buffer, c), buffer.actions[c])[:, 0] for c in chunks]
    )
    won = buffer.rewards[rows, 0] > 0.5
    states, actions = buffer.observations["state"][:, 0], buffer.actions[:, 0]
    one_step = np.array([stop_group(states[i], actions[i]) == "close and stop" for i in rows])
    return {
        "n": len(rows),
        "success": float(won.mean()),
        "auc": auc(psi[won], psi[~won]),
        "psi_won": float(psi[won].mean()) if won.any() else float("nan"),
        "psi_lost": float(psi[~won].mean()) if (~won).any() else float("nan"),
        "close_stop_n": int(one_step.sum()),
        "close_stop_success": float(won[one_step].mean()) if one_step.any() else float("nan"),
        "close_stop_psi": float(psi[one_step].mean()) if one_step.any() else float("nan"),
        "close_stop_auc": auc(psi[won & one_step], psi[~won & one_step]),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("replay", type=Path, help="a run's replay_buffer.pkl (SB3 Dict replay)")
    p.add_argument("--env", default="BinGrasp-v1")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--obs-mode", default="rgb_wrist_proprio")
    p.add_argument("--variant", default="q2f")
    p.add_argument("--online", type=int, default=10_000, help="newest transitions: online phase")
    p.add_argument("--held-out", type=float, default=0.3, help="share of its episodes held out")
    p.add_argument(
        "--keep",
        type=float,
        default=1.0,
        help="share of the other online episodes that train (fewer distinct grasps)",
    )
    p.add_argument(
        "--keep-warm",
        type=float,
        default=1.0,
        help="share of the warm-start episodes (older than --online) that train: how the "
        "held-out AUC grows with the number of distinct scripted grasps",
    )
    p.add_argument(
        "--extra",
        default=None,
        metavar="DATASET",
        help="a Minari dataset id (or folder) whose episodes also train, e.g. more scripted ones",
    )
    p.add_argument(
        "--data-path", default=None, help="where --extra's dataset is (default: Minari's root)"
    )
    p.add_argument(
        "--blank",
        nargs="*",
        default=[],
        metavar="KEY",
        help="observation keys set to zero in training and scoring, e.g. image (the "
        "shoulder view): does the critic judge the grasp without it?",
    )
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--targets", choices=("td", "final"), default="td")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Q2Opt settings")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--csv", type=Path, default=None)
    args = p.parse_args(argv)
    th.set_num_threads(args.threads)
    if not (0.0 <= args.keep <= 1.0 and 0.0 <= args.keep_warm <= 1.0):
        p.error("--keep and --keep-warm must be in [0, 1]")
    if not 0.0 < args.held_out < 1.0:
        p.error("--held-out must be in (0, 1)")
    if not args.replay.is_file():
        p.error(f"no replay buffer at {args.replay}")
    buffer = load_from_pkl(args.replay)
    if not isinstance(buffer.observations, dict):
        p.error(f"{args.replay} is not a Dict replay buffer (obs_mode with a gripper state)")
    for key in args.blank:
        if key not in buffer.observations:
            p.error(f"--blank {key}: the replay's observations are {sorted(buffer.observations)}")
        buffer.observations[key][...] = 0
        buffer.next_observations[key][...] = 0
    try:
        settings = parse_settings(args.set)
        train, held = split(
            episodes_of(buffer), args.online, args.held_out, args.seed, args.keep, args.keep_warm
        )
        env = gym.make(args.env, image_size=args.image_size, obs_mode=args.obs_mode)
        final_only = args.targets == "final"
        extra = datasets.load(args.extra, data_path=args.data_path) if args.extra else None
        model = fresh_critic(
            env, buffer, train, args.variant, settings, args.seed, final_only, extra
        )
        for key in args.blank if extra is not None else ():  # the replay's rows came blanked
            model.replay_buffer.observations[key][...] = 0
            model.replay_buffer.next_observations[key][...] = 0
    except (ValueError, datasets.DatasetError) as err:
        p.error(str(err))
    held_rows = final_rows(buffer, held)
    fit_rows = final_rows(buffer, train[-len(held) :])  # the newest training episodes
    print(
        f"{args.replay}: {len(train)} train / {len(held)} held-out episodes"
        + (f" + {extra.total_episodes} of {args.extra}" if extra is not None else "")
        + f" ({model.replay_buffer.size()} transitions in the replay); {args.variant}, targets "
        f"{args.targets}, settings {settings}" + (f", blank {args.blank}" if args.blank else ""),
        flush=True,
    )
    out, done, start = [], 0, time.perf_counter()
    while done < args.steps:
        chunk = min(args.eval_every, args.steps - done)
        model.train(gradient_steps=chunk, batch_size=model.batch_size)
        done += chunk
        h, f = score(model, buffer, held_rows), score(model, buffer, fit_rows)
        out.append(
            {
                "steps": done,
                **{f"held_{k}": v for k, v in h.items()},
                **{f"fit_{k}": v for k, v in f.items()},
                "seconds": round(time.perf_counter() - start, 1),
                "settings": " ".join(args.set),
                "targets": args.targets,
            }
        )
        print(
            f"{done:6d} steps | held out: {h['n']} stops (success {h['success']:.2f}) AUC "
            f"{h['auc']:.3f}, ψ {h['psi_won']:.3f} vs {h['psi_lost']:.3f}; close and stop "
            f"{h['close_stop_n']} (success {h['close_stop_success']:.2f}, ψ "
            f"{h['close_stop_psi']:.2f}): AUC {h['close_stop_auc']:.3f} | fit: AUC {f['auc']:.3f} "
            f"(close and stop {f['close_stop_auc']:.3f}) | {out[-1]['seconds']:.0f} s",
            flush=True,
        )
    env.close()
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(out[0]))
            writer.writeheader()
            writer.writerows(out)


if __name__ == "__main__":
    main()
