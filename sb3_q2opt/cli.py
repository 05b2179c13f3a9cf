"""The ``q2opt`` command: train, evaluate and collect datasets from the shell.

``q2opt`` with no arguments runs the README's main job: a short CPU training run of Q2F-Opt on
BinGrasp-v0 at 64x64 that ends with a success rate, a saved model and a learning-curve plot.

Subcommands::

    q2opt train --env BinGrasp-v0 --variant q2f --risk "wang(-0.75)" --timesteps N \\
                --image-size 64 --seed 0 --out DIR
    q2opt train --dataset ID --variant q2f --gradient-steps N --out DIR
    q2opt eval MODEL.zip --episodes N [--protocol without-replacement] [--object-split test]
    q2opt collect --env BinGrasp-v0 --image-size 64 --policy scripted|oracle|random|MODEL.zip \\
                  [--epsilon 0.2] --episodes N --dataset-id bingrasp/NAME-v0 [--workers K]

Errors that a user can fix (a bad argument, an unknown or damaged dataset) are printed as one line
``q2opt: error: ...`` with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# Defaults of the README's main job: small enough for a 2-core CPU in a few minutes.
MAIN_JOB = {
    "env": "BinGrasp-v0",
    "variant": "q2f",
    "timesteps": 3000,
    "exploration_steps": 1500,
    "image_size": 64,
    "seed": 0,
    "out": "runs/q2opt-main",
    "eval_freq": 1000,
    "eval_episodes": 20,
}

ENV_INFO_KEY = "q2opt_env"  # attribute saved inside the model .zip: env id and kwargs


class CliError(Exception):
    """An error the user can fix; printed without a traceback."""


# --------------------------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------------------------- #


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    if getattr(args, "image_size", None) is not None:
        kwargs["image_size"] = int(args.image_size)
    if getattr(args, "object_split", None):
        kwargs["object_split"] = args.object_split
    if getattr(args, "object_set", None):
        kwargs["object_set"] = args.object_set
    if getattr(args, "obs_mode", None):
        kwargs["obs_mode"] = args.obs_mode
    return kwargs


def _make_env(env_id: str, kwargs: dict[str, Any], seed: int | None = None):
    import gymnasium as gym

    import grasp_gym  # noqa: F401  (registers BinGrasp-v0)

    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise CliError(f"cannot make env {env_id!r}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise CliError(f"bad env arguments for {env_id!r} {kwargs}: {exc}") from exc
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def _policy_name(observation_space) -> str:
    from gymnasium import spaces
    from stable_baselines3.common.preprocessing import is_image_space

    if isinstance(observation_space, spaces.Dict):
        return "MultiInputPolicy"
    if is_image_space(observation_space, check_channels=False):
        return "CnnPolicy"
    return "MlpPolicy"


class _EvalCsvCallback:
    """Builds the EvalCallback hook that appends one csv row per evaluation."""

    def __init__(self, path: Path):
        self.path = path
        self.rows: list[dict[str, float]] = []

    def make(self):
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class _Row(BaseCallback):
            def _on_step(self) -> bool:
                ev = self.parent
                successes = list(getattr(ev, "_is_success_buffer", []))
                row = {
                    "timesteps": int(self.num_timesteps),
                    "success_rate": float(sum(successes) / len(successes))
                    if successes
                    else float("nan"),
                    "mean_reward": float(ev.last_mean_reward),
                    "episodes": len(successes),
                    "wall_s": round(time.time() - outer.start, 1),
                }
                outer.rows.append(row)
                outer.write()
                return True

        self.start = time.time()
        return _Row()

    def write(self) -> None:
        with self.path.open("w", newline="") as fh:
            writer = csv.DictWriter(
                fh, fieldnames=["timesteps", "success_rate", "mean_reward", "episodes", "wall_s"]
            )
            writer.writeheader()
            writer.writerows(self.rows)


def plot_learning_curve(csv_path: Path, png_path: Path, title: str, baseline: float | None = None):
    """Plot evaluation success rate against environment steps from an ``eval.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    xs = [int(r["timesteps"]) for r in rows]
    ys = [float(r["success_rate"]) for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.plot(xs, ys, marker="o", label="evaluation (deterministic CEM)")
    if baseline is not None:
        ax.axhline(baseline, color="gray", ls="--", label=f"scripted policy ({baseline:.0%})")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("grasp success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


# --------------------------------------------------------------------------------------------- #
# train
# --------------------------------------------------------------------------------------------- #


def cmd_train(args: argparse.Namespace) -> int:
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    from sb3_q2opt import Q2Opt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    if args.dataset:
        return _train_offline(args, out)

    env_kwargs = _env_kwargs(args)
    probe = _make_env(args.env, env_kwargs)  # validates the env arguments before anything else
    probe.close()
    import grasp_gym  # noqa: F401

    env = make_vec_env(args.env, n_envs=args.n_envs, seed=args.seed, env_kwargs=env_kwargs)
    eval_env = make_vec_env(args.env, n_envs=1, seed=args.seed + 10_000, env_kwargs=env_kwargs)
    model_kwargs: dict[str, Any] = {
        "variant": args.variant,
        "risk": args.risk,
        "seed": args.seed,
        "device": args.device,
        "verbose": 0,
    }
    if args.exploration_steps is not None:
        model_kwargs["exploration_steps"] = args.exploration_steps
    if args.batch_size is not None:
        model_kwargs["batch_size"] = args.batch_size
    if args.buffer_size is not None:
        model_kwargs["buffer_size"] = args.buffer_size
    if args.learning_starts is not None:
        model_kwargs["learning_starts"] = args.learning_starts
    try:
        model = Q2Opt(_policy_name(env.observation_space), env, **model_kwargs)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    setattr(model, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
    eval_env = model._wrap_env(eval_env)  # the same wrappers as training (VecTransposeImage)
    model.set_logger(
        configure(
            str(out / "logs"),
            ["stdout", "csv", "tensorboard"] if args.verbose else ["csv", "tensorboard"],
        )
    )

    rows = _EvalCsvCallback(out / "eval.csv")
    eval_cb = EvalCallback(
        eval_env,
        n_eval_episodes=args.eval_episodes,
        eval_freq=max(1, args.eval_freq // args.n_envs),
        deterministic=True,
        log_path=str(out / "eval"),
        best_model_save_path=None,
        callback_after_eval=rows.make(),
        verbose=0,
    )
    ckpt_cb = CheckpointCallback(
        save_freq=max(1, args.checkpoint_freq // args.n_envs),
        save_path=str(out / "checkpoints"),
        name_prefix="q2opt",
    )
    t0 = time.time()
    model.learn(
        total_timesteps=args.timesteps,
        callback=[eval_cb, ckpt_cb],
        progress_bar=not args.no_progress,
    )
    model_path = out / "model.zip"
    model.save(model_path, include=[ENV_INFO_KEY])
    (out / "config.json").write_text(
        json.dumps({**vars(args), "env_kwargs": env_kwargs}, indent=2, default=str)
    )

    final = _final_success(model, args.env, env_kwargs, args.final_episodes, args.seed + 20_000)
    rows.rows.append(
        {
            "timesteps": int(model.num_timesteps),
            "success_rate": final,
            "mean_reward": float("nan"),
            "episodes": args.final_episodes,
            "wall_s": round(time.time() - t0, 1),
        }
    )
    rows.write()
    title = (
        f"{args.variant}"
        + (f" {args.risk}" if args.risk else "")
        + f" on {args.env} {env_kwargs.get('image_size', '')}px"
    )
    scripted = _scripted_success(args.env, env_kwargs, args.final_episodes, args.seed + 20_000)
    plot_learning_curve(out / "eval.csv", out / "learning_curve.png", title, baseline=scripted)
    env.close()
    eval_env.close()
    print(
        f"success rate {final:.3f} over {args.final_episodes} episodes after "
        f"{model.num_timesteps} steps ({time.time() - t0:.0f} s)"
    )
    if scripted is not None:
        print(f"scripted exploration policy on the same episodes: {scripted:.3f}")
    print(f"model: {model_path}\neval csv: {out / 'eval.csv'}\nplot: {out / 'learning_curve.png'}")
    return 0


def _final_success(
    model, env_id: str, env_kwargs: dict[str, Any], episodes: int, seed: int
) -> float:
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    successes = _run_episodes(model, env, episodes)
    env.close()
    return float(sum(successes) / max(1, len(successes)))


def _run_episodes(model, vec_env, episodes: int) -> list[bool]:
    """Deterministic episodes on a 1-env VecEnv; returns the per-episode success flags.

    ``model`` is anything with SB3's ``predict`` (a Q2Opt model, the scripted policy, ...).
    """
    successes: list[bool] = []
    obs = vec_env.reset()
    state, starts = None, np.ones(1, dtype=bool)
    while len(successes) < episodes:
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        obs, _, dones, infos = vec_env.step(action)
        starts = dones
        if dones[0]:
            successes.append(bool(infos[0].get("is_success", False)))
    return successes


def _scripted_success(env_id: str, env_kwargs: dict[str, Any], episodes: int, seed: int):
    """Success of the scripted exploration policy on the same episodes (None: not BinGrasp)."""
    from stable_baselines3.common.env_util import make_vec_env

    import grasp_gym

    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    try:
        policy = grasp_gym.ScriptedGraspPolicy(env, seed=seed)
    except ValueError:
        env.close()
        return None
    successes = _run_episodes(policy, env, episodes)
    env.close()
    return float(sum(successes) / max(1, len(successes)))


def _train_offline(args: argparse.Namespace, out: Path) -> int:
    from sb3_q2opt import Q2Opt, data

    try:
        dataset = data.load(args.dataset)
    except data.DatasetError as exc:
        raise CliError(str(exc)) from exc
    env_id = args.env
    env_kwargs = _env_kwargs(args)
    env_kwargs = {**data.dataset_env_kwargs(dataset), **env_kwargs}
    env = _make_env(env_id, env_kwargs, seed=args.seed)
    try:
        model = Q2Opt(
            _policy_name(env.observation_space),
            env,
            variant=args.variant,
            risk=args.risk,
            seed=args.seed,
            device=args.device,
            **({"batch_size": args.batch_size} if args.batch_size else {}),
        )
        setattr(model, ENV_INFO_KEY, {"id": env_id, "kwargs": env_kwargs})
        model.learn_offline(
            dataset, gradient_steps=args.gradient_steps, progress_bar=not args.no_progress
        )
    except data.DatasetError as exc:
        raise CliError(str(exc)) from exc
    model.save(out / "model.zip", include=[ENV_INFO_KEY])
    final = _final_success(model, env_id, env_kwargs, args.final_episodes, args.seed + 20_000)
    env.close()
    print(
        f"offline {args.variant} on {args.dataset}: success rate {final:.3f} "
        f"over {args.final_episodes} episodes"
    )
    print(f"model: {out / 'model.zip'}")
    return 0


# --------------------------------------------------------------------------------------------- #
# eval
# --------------------------------------------------------------------------------------------- #


def cmd_eval(args: argparse.Namespace) -> int:
    from sb3_q2opt import Q2Opt

    path = Path(args.model)
    if not path.exists():
        raise CliError(f"no such model file: {path}")
    try:
        model = Q2Opt.load(path, device=args.device)
    except Exception as exc:  # a damaged or foreign zip: say so in one line
        raise CliError(f"cannot load model {path}: {exc}") from exc
    info = getattr(model, ENV_INFO_KEY, None) or {}
    env_id = args.env or info.get("id", "BinGrasp-v0")
    env_kwargs = dict(info.get("kwargs", {}))
    if "image_size" not in env_kwargs:
        shape = getattr(model.observation_space, "shape", None)
        if shape is not None and len(shape) == 3:
            env_kwargs["image_size"] = int(shape[1] if shape[0] == 3 else shape[0])
    env_kwargs.update(_env_kwargs(args))

    if args.protocol == "without-replacement":
        import grasp_gym

        env = _make_env(env_id, env_kwargs, seed=args.seed)
        result = grasp_gym.evaluate_without_replacement(
            model, env, objects=args.objects, attempts=args.objects, rounds=args.rounds
        )
        env.close()
        print(
            f"success rate {result.success_rate:.3f} over {result.successes.size} attempts "
            f"({args.rounds} rounds of {args.objects} grasps without replacement)"
        )
        return 0

    from stable_baselines3.common.env_util import make_vec_env

    import grasp_gym  # noqa: F401

    env = make_vec_env(env_id, n_envs=1, seed=args.seed, env_kwargs=env_kwargs)
    successes = _run_episodes(model, env, args.episodes)
    env.close()
    rate = sum(successes) / len(successes)
    print(f"success rate {rate:.3f} over {len(successes)} episodes")
    return 0


# --------------------------------------------------------------------------------------------- #
# collect
# --------------------------------------------------------------------------------------------- #


def cmd_collect(args: argparse.Namespace) -> int:
    from sb3_q2opt import data

    env_kwargs = _env_kwargs(args)
    try:
        ds = data.collect(
            args.env,
            env_kwargs=env_kwargs,
            policy=args.policy,
            epsilon=args.epsilon,
            episodes=args.episodes,
            dataset_id=args.dataset_id,
            workers=args.workers,
            seed=args.seed,
            progress_bar=not args.no_progress,
        )
    except data.CollectionInterrupted as exc:
        print(f"q2opt: {exc}", file=sys.stderr)
        return 130
    except (data.DatasetError, OSError) as exc:
        raise CliError(str(exc)) from exc
    print(f"dataset {args.dataset_id}: {ds.total_episodes} episodes, {ds.total_steps} steps")
    return 0


# --------------------------------------------------------------------------------------------- #
# parser
# --------------------------------------------------------------------------------------------- #


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="q2opt",
        description="Quantile QT-Opt on Gymnasium / Stable-Baselines3. With no arguments: the "
        "README's main job (a short CPU training run on BinGrasp-v0 at 64x64).",
    )
    sub = parser.add_subparsers(dest="command")

    def env_args(p: argparse.ArgumentParser, default_env: str | None = "BinGrasp-v0") -> None:
        p.add_argument("--env", default=default_env, help="Gymnasium env id (default %(default)s)")
        p.add_argument("--image-size", type=_positive_int, default=None, help="square image size")
        p.add_argument("--object-split", choices=["train", "test"], default=None)
        p.add_argument("--object-set", choices=["procedural", "random_urdfs"], default=None)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--device", default="auto")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")

    t = sub.add_parser("train", help="train QT-Opt / Q2R-Opt / Q2F-Opt online or from a dataset")
    env_args(t)
    t.add_argument("--variant", choices=["qtopt", "q2r", "q2f"], default=MAIN_JOB["variant"])
    t.add_argument("--risk", default=None, help='risk distortion, e.g. "wang(-0.75)", "cvar(0.4)"')
    t.add_argument("--timesteps", type=_positive_int, default=MAIN_JOB["timesteps"])
    t.add_argument(
        "--exploration-steps",
        type=int,
        default=None,
        help="steps of the scripted exploration policy (algorithm default: 5000)",
    )
    t.add_argument("--batch-size", type=_positive_int, default=None)
    t.add_argument("--buffer-size", type=_positive_int, default=None)
    t.add_argument(
        "--learning-starts",
        type=int,
        default=None,
        help="env steps before the first gradient step (algorithm default: 1000)",
    )
    t.add_argument("--n-envs", type=_positive_int, default=1)
    t.add_argument("--eval-freq", type=_positive_int, default=MAIN_JOB["eval_freq"])
    t.add_argument("--eval-episodes", type=_positive_int, default=MAIN_JOB["eval_episodes"])
    t.add_argument("--final-episodes", type=_positive_int, default=50)
    t.add_argument("--checkpoint-freq", type=_positive_int, default=10_000)
    t.add_argument("--out", default=MAIN_JOB["out"])
    t.add_argument("--dataset", default=None, help="train offline from this Minari dataset id")
    t.add_argument("--gradient-steps", type=_positive_int, default=1000)
    t.add_argument("--verbose", action="store_true", help="also print SB3's logger to stdout")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="print a saved model's success rate")
    e.add_argument("model", help="MODEL.zip saved by q2opt train or Q2Opt.save")
    env_args(e, default_env=None)
    e.add_argument("--episodes", type=_positive_int, default=50)
    e.add_argument("--protocol", choices=["episodes", "without-replacement"], default="episodes")
    e.add_argument("--objects", type=_positive_int, default=6, help="without-replacement: bin size")
    e.add_argument("--rounds", type=_positive_int, default=5, help="without-replacement: rounds")
    e.set_defaults(func=cmd_eval)

    c = sub.add_parser("collect", help="record an episode dataset (Minari)")
    env_args(c)
    c.add_argument("--policy", default="scripted", help="scripted | oracle | random | MODEL.zip")
    c.add_argument("--epsilon", type=float, default=0.0)
    c.add_argument("--episodes", type=_positive_int, required=True)
    c.add_argument("--dataset-id", required=True, help="e.g. bingrasp/scripted-v0")
    c.add_argument("--workers", type=_positive_int, default=1)
    c.set_defaults(func=cmd_collect)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if not argv:  # the README's main job
        argv = [
            "train",
            "--env",
            MAIN_JOB["env"],
            "--variant",
            MAIN_JOB["variant"],
            "--timesteps",
            str(MAIN_JOB["timesteps"]),
            "--exploration-steps",
            str(MAIN_JOB["exploration_steps"]),
            "--image-size",
            str(MAIN_JOB["image_size"]),
            "--seed",
            str(MAIN_JOB["seed"]),
            "--out",
            MAIN_JOB["out"],
        ]
        print(f"q2opt: running the main job: q2opt {' '.join(argv)}")
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"q2opt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("q2opt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
