"""``q2opt train --distributed``: the same run on Ray actors (:mod:`sb3_q2opt.distributed`).

    q2opt train --distributed --collectors 2 --bellman-updaters 1 --timesteps 20000 --out DIR
    q2opt train --distributed --address auto ...           # a running cluster (ray start)
    q2opt train --distributed --resume DIR/run ...          # continue a stopped run

Everything else (env, variant, preset, ``--set``, evaluation, plot, model.zip) is ``q2opt
train``'s. The run folder (``--resume``; default ``OUT/run``) holds the learner's checkpoint,
the episode database and the counts.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

from q2opt.recipe import positive_int
from sb3_q2opt.distributed import DistributedQ2Opt  # Ray itself is imported when a run needs it

__all__ = ["add_distributed_arguments", "distributed_run"]


def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("distributed (Ray; pip install 'q2opt[ray]')")
    group.add_argument("--distributed", action="store_true", help="train on Ray actors")
    group.add_argument(
        "--collectors", type=positive_int, default=1, help="K collectors (one env each)"
    )
    group.add_argument(
        "--bellman-updaters", type=positive_int, default=1, help="M Bellman updaters"
    )
    group.add_argument(
        "--address",
        default=None,
        help="a Ray cluster: auto | HOST:PORT | ray://HOST:PORT (default: a local instance)",
    )
    group.add_argument(
        "--resume", default=None, metavar="DIR", help="continue the run in this run folder"
    )
    group.add_argument(
        "--weight-sync-steps", type=positive_int, default=20, help="gradient steps between weights"
    )
    group.add_argument(
        "--checkpoint-every",
        type=positive_int,
        default=500,
        help="gradient steps between checkpoints",
    )
    group.add_argument(
        "--restart-collectors-every",
        type=positive_int,
        default=None,
        metavar="N",
        help="restart each collector's process after N episodes (bounds pybullet's memory in "
        "long runs; default: never)",
    )


def _policy(space: spaces.Space) -> str:
    if isinstance(space, spaces.Dict):
        return "MultiInputPolicy"
    return "CnnPolicy" if is_image_space(space, check_channels=False) else "MlpPolicy"


def distributed_run(
    args: argparse.Namespace,
    env_kwargs: dict[str, Any],
    model_kwargs: dict[str, Any],
    out: Path,
    observation_space: spaces.Space,
) -> Any:
    """The :class:`~sb3_q2opt.distributed.DistributedQ2Opt` of these arguments (validated now:
    counts, Ray, the address, the env, the settings).

    :raises ValueError: a bad setting, in one line
    :raises ImportError: Ray is not installed (the message says how to install it)
    """
    if args.n_envs != 1:
        raise ValueError("--n-envs is for single-process training; use --collectors K")
    return DistributedQ2Opt(
        _policy(observation_space),
        args.env,
        env_kwargs=env_kwargs,
        collectors=args.collectors,
        bellman_updaters=args.bellman_updaters,
        address=args.address,
        run_dir=args.resume or str(out / "run"),
        weight_sync_steps=args.weight_sync_steps,
        checkpoint_every=args.checkpoint_every,
        restart_collectors_every=args.restart_collectors_every,
        **model_kwargs,
    )
