"""The ``q2opt`` command: train, evaluate and collect datasets from the shell.

``q2opt`` with no arguments runs the README's main job: a short CPU training run of QT-Opt on
BinGrasp-v1 at 64x64 that ends with a success rate, a saved model and a learning-curve plot.

Subcommands::

    q2opt train --env BinGrasp-v1 --variant q2f --risk "wang(-0.75)" --timesteps N \\
                --image-size 64 --seed 0 --out DIR
    q2opt train --dataset ID --variant q2f --gradient-steps N --out DIR
    q2opt train --pretrain ID [--pretrain-steps 1000] ...   (online, the replay starting with ID)
    q2opt train --pretrain-episodes 0 ...   (BinGrasp without the recipe's warm start)
    q2opt eval MODEL.zip --episodes N [--protocol without-replacement] [--object-split test]
    q2opt train ... --checkpoint-freq 5000 --snapshot-from 10000   (also DIR/ensemble.zip, scored;
                                            BinGrasp runs of >= 15000 env steps do it by default)
    q2opt ensemble RUN/checkpoints --from 10000 --out ensemble.zip   (or MODEL.zip MODEL.zip ...)
    q2opt collect --env BinGrasp-v1 --image-size 64 --policy scripted|oracle|random|MODEL.zip \\
                  [--epsilon 0.2] [--random-binary-probs 0.5 0.05] --episodes N
                  --dataset-id bingrasp/NAME-v0 [--workers K]

``train`` uses the CPU recipe of :mod:`q2opt.recipe` unless a flag says otherwise: on BinGrasp
the wrist view, a warm start on 2000 scripted episodes that the first run records (under
``MINARI_DATASETS_PATH``, 2-12 minutes on 2 cores) and later runs reuse, and in runs of 15 000 env
steps or more a snapshot ensemble of the checkpoints from 10 000 env steps on as the final policy
(``DIR/ensemble.zip``, scored beside the last model; ``--no-snapshot`` keeps the last model
alone). ``--preset paper`` is the paper's settings and observation, with no warm start and no
ensemble.

Each command first prints a header line with its settings (``threads N`` among them). Progress:
on a terminal a progress bar; otherwise (a pipe, a log file) a plain line every 500 env steps or
30 s (``train``; ``train --distributed``: every 30 s, with gradient steps/s, samples per insert,
weights lag and restarts too) or every 10 episodes or 30 s (``eval`` and the final
evaluations); ``--no-progress`` turns both off. ``--threads N`` sets torch's thread count (and
``OMP_NUM_THREADS`` for worker processes); see :func:`default_threads`.

Errors that a user can fix (a bad argument, an unknown or damaged dataset) are printed as one line
``q2opt: error: ...`` with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.preprocessing import is_image_space

import grasp_gym  # registers BinGrasp-v1; its evaluate_without_replacement
from q2opt.distributed_cli import add_distributed_arguments, distributed_run
from q2opt.evaluation import (
    EvalCsvCallback,
    evaluate,
    mean_return,
    plot_learning_curve,
    regrasp_after_empty_close,
    reports_success,
    result_line,
    scripted_success,
    success_rate,
)
from q2opt.progress import ProgressLine, ProgressLogCallback
from q2opt.recipe import Recipe, WarmStart, env_recipe, parse_settings, positive_int
from sb3_q2opt import Q2Opt, datasets
from sb3_q2opt.presets import PRESETS
from sb3_q2opt.rollout import Episode

__all__ = ["CliError", "ENV_INFO_KEY", "MAIN_JOB", "build_parser", "default_threads", "main"]

# Defaults of the README's main job: small enough for a 2-core CPU in a few minutes.
#: The env of ``train`` and ``collect`` when neither ``--env`` nor a dataset names one.
DEFAULT_ENV = "BinGrasp-v1"

MAIN_JOB = {
    "env": DEFAULT_ENV,
    # Q2R-Opt: as fast as QT-Opt here (~1.5x Q2F-Opt's env steps/s) and, over four seeds of
    # this job, the steadiest (0.22-0.26, where QT-Opt's ranged 0.00-0.28; docs/results.md 1n)
    "variant": "q2r",
    "timesteps": 1000,
    "pretrain_episodes": 200,  # the recipe's warm start, a tenth of it
    "pretrain_steps": 500,
    "image_size": 64,
    "seed": 0,
    "out": "runs/q2opt-main",
    "eval_freq": 500,
    "eval_episodes": 20,
}

ENV_INFO_KEY = "q2opt_env"  # attribute saved inside the model .zip: env id and kwargs
#: ``train``'s env steps between checkpoints where neither a flag nor the recipe sets them.
CHECKPOINT_FREQ = 10_000
#: Progress lines off a terminal: train every this many env steps or seconds ...
PROGRESS_STEPS, PROGRESS_SECONDS = 500, 30.0
#: ... evaluations every this many episodes (or seconds).
PROGRESS_EPISODES = 10


class CliError(Exception):
    """An error the user can fix; printed without a traceback."""


# --------------------------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------------------------- #


def default_threads() -> int:
    """Torch threads when ``--threads`` is not given: half the CPUs this process may use, 1 to 4.

    Torch's own default is one thread per core. ``q2opt`` alternates env steps (pybullet,
    single-threaded) with small-batch gradient steps on small images, which gain little beyond a
    few threads; a full pool then competes with the env's worker processes and with whatever
    else runs on the machine (its spinning threads oversubscribe a 2-core CPU). Half the cores,
    at most 4, leaves room for them; on a 2-core machine that is 1. Measured there with other
    jobs running (load 4-6): Q2F-Opt training on BinGrasp at 64x64 ran at 6-8 env steps/s with
    1 thread against 1.1 with torch's default of 2.
    """
    return max(1, min(4, _cpus() // 2))


def _cpus() -> int:
    """The CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _set_threads(n: int) -> None:
    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)  # worker processes started from here inherit it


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


def _make_env(env_id: str, kwargs: dict[str, Any]) -> gym.Env:
    """``gym.make(env_id, **kwargs)``; a bad id or bad arguments become a :class:`CliError`."""
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise CliError(f"cannot make env {env_id!r}: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise CliError(f"bad env arguments for {env_id!r} {kwargs}: {exc}") from exc


def _policy_name(observation_space: spaces.Space) -> str:
    if isinstance(observation_space, spaces.Dict):
        return "MultiInputPolicy"
    if is_image_space(observation_space, check_channels=False):
        return "CnnPolicy"
    return "MlpPolicy"


def _show_bar(args: argparse.Namespace) -> bool:
    """A progress bar: on a terminal, unless ``--no-progress``."""
    return not args.no_progress and sys.stdout.isatty()


def _line_writer(args: argparse.Namespace) -> Callable[[str], None] | None:
    """Where progress lines go: stdout when it is not a terminal; None on one or with
    ``--no-progress``."""
    if args.no_progress or sys.stdout.isatty():
        return None
    return _print


def _print(line: str) -> None:
    print(line, flush=True)


def _episode_log(
    args: argparse.Namespace, label: str, episodes: int
) -> Callable[[Episode], None] | None:
    """A ``run_episodes`` ``on_episode`` hook that prints a progress line every
    :data:`PROGRESS_EPISODES` episodes (or 30 s) off a terminal; None where no lines are due."""
    write = _line_writer(args)
    if write is None:
        return None
    line = ProgressLine(
        label, episodes, "episodes", every=PROGRESS_EPISODES, every_s=PROGRESS_SECONDS, write=write
    )
    done: list[Episode] = []

    def on_episode(episode: Episode) -> None:
        done.append(episode)
        success = success_rate(done) if reports_success(done) else None
        line.update(len(done), success=success, force=len(done) == episodes)

    return on_episode


def _collect_log(
    args: argparse.Namespace, total: int, label: str = "q2opt collect"
) -> Callable[[dict[str, Any]], None] | None:
    """``datasets.collect``'s ``on_episode`` hook: a progress line every
    :data:`PROGRESS_EPISODES` episodes (or 30 s) off a terminal; None where no lines are due."""
    write = _line_writer(args)
    if write is None:
        return None
    line = ProgressLine(
        label, total, "episodes", every=PROGRESS_EPISODES, every_s=PROGRESS_SECONDS, write=write
    )

    def on_episode(summary: dict[str, Any]) -> None:
        n = summary["episodes"]
        line.update(n, success=summary["successes"] / n, force=n == total)

    return on_episode


def _header(command: str, args: argparse.Namespace, *names: str, **values: Any) -> None:
    """Print ``q2opt <command>: <name> <value>, ...`` for the ``names`` of ``args`` (their order),
    then ``values``, seed and threads."""
    fields = {**{name: getattr(args, name) for name in names}, **values}
    fields.update(seed=args.seed, threads=args.threads)
    shown = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in fields.items())
    print(f"q2opt {command}: {shown}", flush=True)


# --------------------------------------------------------------------------------------------- #
# train
# --------------------------------------------------------------------------------------------- #


def cmd_train(args: argparse.Namespace) -> int:
    _check_snapshot(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.dataset:
        if args.pretrain is not None or args.pretrain_episodes is not None:
            raise CliError("--pretrain starts an online run, --dataset trains offline: use one")
        return _train_offline(args, out)

    pretrain = _pretrain_dataset(args)  # before the env: its observation settings come first
    args.env = args.env or _dataset_env_id(pretrain) or DEFAULT_ENV
    recipe = env_recipe(args.env, args.preset)
    _resolve_snapshot(args, recipe)
    dataset_env = {} if pretrain is None else datasets.dataset_env_kwargs(pretrain)
    env_kwargs = {**recipe.env_kwargs, **dataset_env, **_env_kwargs(args)}
    eval_env = _make_env(args.env, env_kwargs)  # validates the env arguments before anything else
    warm = None if pretrain is not None else _recipe_warm_start(args, recipe, env_kwargs)
    names = ("env", "variant", "risk", "timesteps", "preset", "n_envs", "device", "out")
    names += ("checkpoint_freq", "snapshot_from")
    if pretrain is not None or warm is not None:
        names += ("pretrain", "pretrain_steps")
    _header("train", args, *names, env_kwargs=env_kwargs)
    model_kwargs: dict[str, Any] = {
        **recipe.settings,
        **(warm.settings if warm is not None else {}),
        **PRESETS[args.preset],
        **recipe.variant_settings.get(args.variant, {}),
        "variant": args.variant,
        "risk": args.risk,
        "seed": args.seed,
        "device": args.device,
        "verbose": 0,
    }
    for name in ("exploration_steps", "batch_size", "buffer_size", "learning_starts"):
        if getattr(args, name) is not None:
            model_kwargs[name] = getattr(args, name)
    try:
        model_kwargs.update(parse_settings(args.set))
    except ValueError as exc:
        raise CliError(f"--set: {exc}") from exc
    run = None
    try:
        if args.distributed:
            run = distributed_run(args, env_kwargs, model_kwargs, out, eval_env.observation_space)
            model = run._check.model
        else:
            env = make_vec_env(args.env, n_envs=args.n_envs, seed=args.seed, env_kwargs=env_kwargs)
            model = Q2Opt(_policy_name(env.observation_space), env, **model_kwargs)
            if warm is not None:  # after the model: its settings are checked before the work
                pretrain = _record_warm_start(args, warm, env_kwargs)
            if pretrain is not None:
                added = model.warm_start(pretrain, args.pretrain_steps)
                print(
                    f"q2opt train: replay starts with {added} transitions of {args.pretrain}, "
                    f"{args.pretrain_steps} offline gradient steps done",
                    flush=True,
                )
    except MemoryError as exc:
        eval_env.close()
        raise _memory_error(exc) from exc
    except (datasets.DatasetError, ValueError, TypeError, ImportError, OSError) as exc:
        # a bad value, an unknown --set name, a --pretrain dataset that does not fit, the
        # recipe's dataset interrupted or not recordable
        eval_env.close()
        raise CliError(str(exc).strip().splitlines()[0]) from exc
    setattr(model, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
    model.set_logger(
        configure(
            str(out / "logs"),
            ["stdout", "csv", "tensorboard"] if args.verbose else ["csv", "tensorboard"],
        )
    )
    write = _line_writer(args)
    rows = EvalCsvCallback(
        eval_env,
        out / "eval.csv",
        eval_freq=max(1, args.eval_freq // args.n_envs),
        n_eval_episodes=args.eval_episodes,
        seed=args.seed + 10_000,
        write=write,
    )
    callbacks: list[BaseCallback] = [
        rows,
        CheckpointCallback(
            save_freq=max(1, args.checkpoint_freq // args.n_envs),
            save_path=str(out / "checkpoints"),
            name_prefix="q2opt",
        ),
    ]
    if write is not None and run is None:  # (a distributed run prints its own lines)
        callbacks.append(
            ProgressLogCallback(
                args.timesteps, every=PROGRESS_STEPS, every_s=PROGRESS_SECONDS, write=write
            )
        )
    t0 = time.time()  # checkpoints saved from here on are this run's
    if run is not None:  # its bar or lines: env and gradient steps/s, samples/insert, lags
        model = run.learn(
            args.timesteps,
            callback=callbacks,
            log_interval=PROGRESS_SECONDS,
            progress_bar=_show_bar(args),
            progress_lines=write,
        )
        setattr(model, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
    else:
        model.learn(args.timesteps, callback=callbacks, progress_bar=_show_bar(args))
        env.close()
    model_path = out / "model.zip"
    model.save(model_path, include=[ENV_INFO_KEY])
    (out / "config.json").write_text(
        json.dumps({**vars(args), "env_kwargs": env_kwargs}, indent=2, default=str)
    )

    seed = args.seed + 20_000  # the final episodes: the model's and the scripted policy's
    episodes = _final_eval(args, model, eval_env, seed, "q2opt final eval")
    final = success_rate(episodes)
    rows.add_row(final, mean_return(episodes), len(episodes))
    scripted = scripted_success(
        eval_env,
        args.final_episodes,
        seed,
        on_episode=_episode_log(args, "q2opt scripted baseline", args.final_episodes),
    )
    try:
        snapshot = _snapshot_ensemble(args, out, model, t0, env_kwargs, eval_env, seed)
    finally:
        eval_env.close()
    title = (
        f"{args.variant}"
        + (f" {args.risk}" if args.risk else "")
        + f" on {args.env}"
        + (f" {env_kwargs['image_size']}px" if env_kwargs.get("image_size") else "")
    )
    metric = "success_rate" if reports_success(episodes) else "mean_reward"
    members, ensemble_episodes = snapshot or ([], [])
    ensemble_point = None
    if snapshot is not None:
        score = success_rate if metric == "success_rate" else mean_return
        ensemble_point = (f"snapshot ensemble ({len(members)} models)", score(ensemble_episodes))
    plot_learning_curve(
        out / "eval.csv",
        out / "learning_curve.png",
        title,
        baseline=scripted,
        metric=metric,
        ensemble=ensemble_point,
    )
    print(f"{result_line(episodes)} after {model.num_timesteps} steps ({time.time() - t0:.0f} s)")
    _print_regrasp(episodes)
    if scripted is not None:
        print(f"scripted exploration policy on the same episodes: {scripted:.3f}")
    if snapshot is not None:
        print(
            f"final policy, the snapshot ensemble of {len(members)} models from "
            f"{args.snapshot_from} env steps on, the same episodes: "
            + result_line(ensemble_episodes)
        )
        _print_regrasp(ensemble_episodes)
        print(f"ensemble: {out / 'ensemble.zip'}")
    print(f"model: {model_path}\neval csv: {out / 'eval.csv'}\nplot: {out / 'learning_curve.png'}")
    return 0


def _final_eval(
    args: argparse.Namespace, model: Any, env: gym.Env, seed: int, what: str
) -> list[Episode]:
    """The ``--final-episodes`` episodes of ``model`` from reset seed ``seed``, their progress
    lines headed ``what``."""
    return evaluate(
        model,
        env,
        args.final_episodes,
        seed,
        on_episode=_episode_log(args, what, args.final_episodes),
    )


def _check_snapshot(args: argparse.Namespace) -> None:
    """``--snapshot-from`` / ``--no-snapshot`` refused before any work where they contradict
    each other or ask an ensemble of an offline run."""
    if args.snapshot_from is None:
        return
    if args.no_snapshot:
        raise CliError(f"--snapshot-from {args.snapshot_from} and --no-snapshot: use one")
    if args.dataset or args.snapshot_from < 0:
        raise CliError(
            "--snapshot-from takes an online run's checkpoints, from >= 0 env steps"
            + (" (not --dataset)" if args.dataset else f", got {args.snapshot_from}")
        )


def _resolve_snapshot(args: argparse.Namespace, recipe: Recipe) -> None:
    """Fill in ``--checkpoint-freq`` and ``--snapshot-from`` where no flag gave them, from the
    recipe's snapshot ensemble (:class:`q2opt.recipe.Snapshot`; BinGrasp's: a checkpoint every
    tenth of the run, at most every 5000 env steps, the ensemble from a fifth of the run and
    10 000 env steps on, where two checkpoints are there) unless ``--no-snapshot`` or the recipe
    has none (then a checkpoint every :data:`CHECKPOINT_FREQ` env steps and the last model
    alone); refuse a ``--snapshot-from`` that leaves fewer than two models."""
    snap = None if args.no_snapshot else recipe.snapshot
    if args.checkpoint_freq is None:
        args.checkpoint_freq = snap.checkpoint_freq(args.timesteps) if snap else CHECKPOINT_FREQ
    freq = args.checkpoint_freq
    if args.snapshot_from is None:
        if snap is not None:
            first = snap.first(args.timesteps, freq)
            if len(range(first, args.timesteps + 1, freq)) >= 2:  # two checkpoints: else the
                args.snapshot_from = first  # run is too short to level off, its last model acts
        return
    n = len(_snapshot_steps(args.snapshot_from, freq, args.timesteps))
    if n < 2:
        raise CliError(
            f"--snapshot-from {args.snapshot_from}: {n} model(s) from there on with "
            f"--checkpoint-freq {freq} and --timesteps {args.timesteps}, at least two are needed"
        )


def _snapshot_steps(start: int, freq: int, timesteps: int) -> list[int]:
    """The env steps of a run's models from ``start`` on: its checkpoints every ``freq`` env
    steps, and its final model where that is not one of them."""
    steps = list(range(freq * -(-start // freq), timesteps + 1, freq))
    if timesteps >= start and (not steps or steps[-1] != timesteps):
        steps.append(timesteps)
    return steps


def _snapshot_ensemble(
    args: argparse.Namespace,
    out: Path,
    model: Q2Opt,
    started: float,
    env_kwargs: dict[str, Any],
    env: gym.Env,
    seed: int,
) -> tuple[list[Path], list[Episode]] | None:
    """``--snapshot-from N`` (the recipe's by default): the run's checkpoints from N env steps
    on (and its final model where no checkpoint was saved at the end) saved as
    ``ensemble.zip`` (``q2opt ensemble``), then scored on the final episodes. Returns its
    members and episodes; None without ``--snapshot-from``, or where this run's checkpoints
    are missing (said in a line; the model is kept)."""
    if args.snapshot_from is None:
        return None
    from sb3_q2opt.ensemble import ensemble_of

    # a resumed distributed run's checkpoints from before the resume are its own too
    since = None if args.distributed and args.resume else started
    paths = _snapshot_members(out, args.snapshot_from, model.num_timesteps, since)
    if len(paths) < 2:
        print(f"snapshot ensemble: {len(paths)} model(s) of this run from {args.snapshot_from} on")
        return None
    ensemble = ensemble_of(paths, device=args.device)
    setattr(ensemble, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
    ensemble.save(out / "ensemble.zip", include=[ENV_INFO_KEY])
    return paths, _final_eval(args, ensemble, env, seed, "q2opt snapshot ensemble")


def _snapshot_members(out: Path, start: int, steps: int, since: float | None) -> list[Path]:
    """The snapshot ensemble's models: ``out/checkpoints/q2opt_<N>_steps.zip`` from ``start``
    to ``steps`` env steps, saved at or after the time ``since`` (None: whenever; older ones are
    an earlier run's in the same ``--out``), and ``out/model.zip`` where no checkpoint was saved
    at ``steps``."""
    from sb3_q2opt.ensemble import checkpoint_files

    found = checkpoint_files(out / "checkpoints", start, prefix="q2opt")
    ours = [
        (n, p) for n, p in found if n <= steps and (since is None or p.stat().st_mtime >= since)
    ]
    paths = [p for _, p in ours]
    if not ours or ours[-1][0] < steps:
        paths.append(out / "model.zip")
    return paths


def _print_regrasp(episodes: list[Episode]) -> None:
    """The re-grasp line of a BinGrasp evaluation (nothing for envs without finger readings)."""
    if not any("finger_closure" in info for ep in episodes for info in ep.infos):
        return
    empty, regrasp = regrasp_after_empty_close(episodes)
    again = "" if regrasp != regrasp else f", re-opened and tried again in {regrasp:.2f} of those"
    print(f"closed on nothing in {empty:.2f} of the episodes{again}")


def _memory_error(exc: MemoryError) -> CliError:
    """The one line for a model whose replay does not fit (numpy's message names its size)."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else "out of memory"
    return CliError(
        f"the model does not fit in memory ({first}): lower --buffer-size or --image-size"
    )


def _dataset_env_id(dataset: Any) -> str | None:
    """The env id a dataset was recorded on (its Minari ``env_spec``), None if unknown."""
    spec = None if dataset is None else dataset.env_spec
    return None if spec is None else spec.id


def _pretrain_dataset(args: argparse.Namespace) -> Any:
    """The ``--pretrain`` dataset, opened (None without one); one-line errors for bad input."""
    if args.pretrain_steps is not None and args.pretrain_steps < 0:
        raise CliError(f"--pretrain-steps must be >= 0, got {args.pretrain_steps}")
    if args.pretrain is None:
        return None
    if args.pretrain_episodes is not None:
        raise CliError(
            "--pretrain-episodes records the recipe's dataset, --pretrain uses yours: use one"
        )
    if args.pretrain_steps is None:
        args.pretrain_steps = 1000
    if args.distributed:
        raise CliError("--pretrain starts a single-process run; drop --distributed")
    try:
        return datasets.load(args.pretrain)
    except datasets.DatasetError as exc:
        raise CliError(f"--pretrain: {exc}") from exc


def _recipe_warm_start(
    args: argparse.Namespace, recipe: Recipe, env_kwargs: dict[str, Any]
) -> WarmStart | None:
    """The recipe's warm start as this run takes it (its episodes and steps set from the flags;
    ``args.pretrain`` and ``args.pretrain_steps`` filled in for the header), or None."""
    episodes = args.pretrain_episodes
    warm = recipe.warm_start
    if warm is None or episodes == 0:
        if args.pretrain_steps is not None:
            raise CliError(
                "--pretrain-steps needs --pretrain DATASET or the recipe's warm start "
                f"({args.env}, --preset {args.preset}: "
                + ("--pretrain-episodes 0 turns it off)" if warm else "it has none)")
            )
        if episodes:
            raise CliError(
                f"--pretrain-episodes: the recipe of {args.env} under --preset {args.preset} has "
                "no warm start; record a dataset with q2opt collect and pass --pretrain DATASET"
            )
        return None
    if episodes is not None and episodes < 0:
        raise CliError(f"--pretrain-episodes must be >= 0, got {episodes}")
    if args.distributed:  # its actors start from an empty replay
        if episodes is not None or args.pretrain_steps is not None:
            raise CliError("the recipe's warm start runs in one process; drop --distributed")
        print(
            "q2opt train: --distributed runs without the recipe's warm start (one process only)",
            flush=True,
        )
        return None
    warm = replace(
        warm,
        episodes=warm.episodes if episodes is None else episodes,
        gradient_steps=warm.gradient_steps if args.pretrain_steps is None else args.pretrain_steps,
    )
    args.pretrain = warm.dataset_id(args.env, env_kwargs)
    args.pretrain_steps = warm.gradient_steps
    return warm


def _record_warm_start(
    args: argparse.Namespace, warm: WarmStart, env_kwargs: dict[str, Any]
) -> Any:
    """The recipe's warm-start dataset: loaded if an earlier run recorded it, else recorded now.

    :raises DatasetError: it is there with fewer episodes, or the recording failed
    """
    dataset = warm.load(args.pretrain)
    if dataset is not None:
        print(f"q2opt train: the recipe's dataset {args.pretrain} is here, reused", flush=True)
        return dataset
    print(
        f"q2opt train: recording the recipe's dataset {args.pretrain}: {warm.episodes} "
        f"{warm.policy} episodes, {warm.epsilon:.0%} random steps, {args.pretrain_workers} "
        "workers (once; later runs reuse it)",
        flush=True,
    )
    return warm.record(
        args.env,
        env_kwargs,
        args.pretrain,
        workers=args.pretrain_workers,
        progress_bar=_show_bar(args),
        on_episode=_collect_log(args, warm.episodes, "q2opt train: recording"),
    )


def _train_offline(args: argparse.Namespace, out: Path) -> int:
    try:
        dataset = datasets.load(args.dataset)
    except datasets.DatasetError as exc:
        raise CliError(str(exc)) from exc
    args.env = args.env or _dataset_env_id(dataset) or DEFAULT_ENV  # the env it was recorded on
    env_kwargs = {**datasets.dataset_env_kwargs(dataset), **_env_kwargs(args)}
    env = _make_env(args.env, env_kwargs)
    try:  # before the model: a dataset of another env is one line, not a replay that fails
        datasets.check_spaces(dataset, env.observation_space, env.action_space)
    except datasets.DatasetError as exc:
        env.close()
        raise CliError(f"{exc} (is --env {args.env} the env it was recorded on?)") from exc
    names = ("dataset", "env", "variant", "risk", "gradient_steps", "device", "out")
    _header("train", args, *names, env_kwargs=env_kwargs)
    write = _line_writer(args)
    progress = (
        None
        if write is None
        else ProgressLogCallback(
            args.gradient_steps,
            label="q2opt train --dataset",
            unit="gradient steps",
            count="calls",
            every=PROGRESS_STEPS,
            every_s=PROGRESS_SECONDS,
            write=write,
        )
    )
    settings = {
        "variant": args.variant,
        "risk": args.risk,
        "seed": args.seed,
        "device": args.device,
        **PRESETS[args.preset],
        **({"batch_size": args.batch_size} if args.batch_size else {}),
    }
    try:
        if args.distributed:  # the paper's offline set-up: Bellman updaters label for the learner
            run = distributed_run(args, env_kwargs, settings, out, env.observation_space)
            setattr(run._check.model, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
            model = run.learn_offline(
                args.dataset,
                args.gradient_steps,
                log_interval=PROGRESS_SECONDS,
                progress_bar=_show_bar(args),
                progress_lines=write,
            )
        else:
            model = Q2Opt(_policy_name(env.observation_space), env, **settings)
            setattr(model, ENV_INFO_KEY, {"id": args.env, "kwargs": env_kwargs})
            model.learn_offline(
                dataset,
                gradient_steps=args.gradient_steps,
                callback=progress,
                progress_bar=_show_bar(args),
            )
    except MemoryError as exc:
        env.close()
        raise _memory_error(exc) from exc
    except (datasets.DatasetError, ValueError, ImportError) as exc:
        env.close()
        raise CliError(str(exc).strip().splitlines()[0]) from exc
    model.save(out / "model.zip", include=[ENV_INFO_KEY])
    episodes = evaluate(
        model,
        env,
        args.final_episodes,
        args.seed + 20_000,
        on_episode=_episode_log(args, "q2opt final eval", args.final_episodes),
    )
    env.close()
    print(f"offline {args.variant} on {args.dataset}: {result_line(episodes)}")
    print(f"model: {out / 'model.zip'}")
    return 0


# --------------------------------------------------------------------------------------------- #
# eval
# --------------------------------------------------------------------------------------------- #


def cmd_eval(args: argparse.Namespace) -> int:
    path = Path(args.model)
    if not path.exists():
        raise CliError(f"no such model file: {path}")
    try:
        model = Q2Opt.load(path, device=args.device)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign zip: say so in one line
        raise CliError(f"cannot load model {path}: {exc}") from exc
    info = getattr(model, ENV_INFO_KEY, None) or {}
    env_id = args.env or info.get("id", DEFAULT_ENV)
    env_kwargs = dict(info.get("kwargs", {}))
    if "image_size" not in env_kwargs:
        shape = getattr(model.observation_space, "shape", None)
        if shape is not None and len(shape) == 3:
            env_kwargs["image_size"] = int(shape[1] if shape[0] == 3 else shape[0])
    env_kwargs.update(_env_kwargs(args))
    env = _make_env(env_id, env_kwargs)
    model.bind_alternatives(env)  # a model that acts with the env's action_alternatives
    _header("eval", args, "model", "protocol", env=env_id, env_kwargs=env_kwargs)
    try:
        if args.protocol == "without-replacement":
            result = grasp_gym.evaluate_without_replacement(
                model,
                env,
                objects=args.objects,
                attempts=args.objects,
                rounds=args.rounds,
                seed=args.seed,
            )
            print(
                f"success rate {result.success_rate:.3f} over {result.successes.size} attempts "
                f"({args.rounds} rounds of {args.objects} grasps without replacement)"
            )
            return 0
        episodes = evaluate(
            model,
            env,
            args.episodes,
            args.seed,
            on_episode=_episode_log(args, "q2opt eval", args.episodes),
        )
    finally:
        env.close()
    print(result_line(episodes))
    _print_regrasp(episodes)
    return 0


# --------------------------------------------------------------------------------------------- #
# ensemble
# --------------------------------------------------------------------------------------------- #


def cmd_ensemble(args: argparse.Namespace) -> int:
    from sb3_q2opt.ensemble import checkpoint_files, ensemble_of

    if args.start < 0:
        raise CliError(f"--from must be >= 0 env steps, got {args.start}")
    paths: list[Path] = []
    for given in map(Path, args.models):
        if given.is_dir():
            try:
                found = [path for _, path in checkpoint_files(given, args.start, args.prefix)]
            except ValueError as exc:
                raise CliError(f"{exc} with --prefix") from exc
            if not found:
                raise CliError(
                    f"{given} holds no checkpoint ({args.prefix or '<prefix>'}_<steps>_steps.zip)"
                    f" from {args.start} env steps on"
                )
            paths.extend(found)
        elif given.is_file():
            paths.append(given)
        else:
            raise CliError(f"no such model file or checkpoint folder: {given}")
    out = Path(args.out)
    if out.suffix != ".zip":
        out = out.with_name(out.name + ".zip")  # where SB3's save writes it
    if any(out.resolve() == path.resolve() for path in paths):
        raise CliError(f"--out {out} is one of the models it is built from: pick another path")
    try:
        model = ensemble_of(paths, device=args.device)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign zip: say so in one line
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise CliError(f"cannot build the ensemble: {first}") from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    names = paths[0].name if len(paths) == 1 else f"{paths[0].name} ... {paths[-1].name}"
    print(
        f"saved {out}: {model.policy.n_critics} critics from {len(paths)} models ({names}), "
        f"acting on the mean of their scores; q2opt eval {out} scores it"
    )
    return 0


# --------------------------------------------------------------------------------------------- #
# collect
# --------------------------------------------------------------------------------------------- #


def cmd_collect(args: argparse.Namespace) -> int:
    env_kwargs = _env_kwargs(args)
    names = ("env", "policy", "epsilon", "random_binary_probs", "episodes", "dataset_id", "workers")
    _header("collect", args, *names, env_kwargs=env_kwargs)
    try:
        ds = datasets.collect(
            args.env,
            env_kwargs=env_kwargs,
            policy=args.policy,
            epsilon=args.epsilon,
            random_binary_probs=args.random_binary_probs,
            episodes=args.episodes,
            dataset_id=args.dataset_id,
            workers=args.workers,
            seed=args.seed,
            progress_bar=_show_bar(args),
            on_episode=_collect_log(args, args.episodes),
        )
    except datasets.CollectionInterrupted as exc:
        print(f"q2opt: {exc}", file=sys.stderr)
        return 130
    except (datasets.DatasetError, OSError) as exc:
        raise CliError(str(exc)) from exc
    print(f"dataset {args.dataset_id}: {ds.total_episodes} episodes, {ds.total_steps} steps")
    return 0


# --------------------------------------------------------------------------------------------- #
# parser
# --------------------------------------------------------------------------------------------- #


def build_parser() -> argparse.ArgumentParser:
    """The ``q2opt`` argument parser (its subcommands: train, eval, ensemble, collect)."""
    parser = argparse.ArgumentParser(
        prog="q2opt",
        description="Quantile QT-Opt on Gymnasium / Stable-Baselines3. With no arguments: the "
        "README's main job (a short CPU training run on BinGrasp-v1 at 64x64).",
    )
    sub = parser.add_subparsers(dest="command")

    def env_args(
        p: argparse.ArgumentParser,
        default_env: str | None = DEFAULT_ENV,
        env_help: str = "Gymnasium env id (default %(default)s)",
    ) -> None:
        p.add_argument("--env", default=default_env, help=env_help)
        p.add_argument("--image-size", type=positive_int, default=None, help="square image size")
        p.add_argument("--object-split", choices=["train", "test"], default=None)
        p.add_argument("--object-set", choices=["procedural", "random_urdfs"], default=None)
        p.add_argument(
            "--obs-mode",
            choices=["rgb", "rgb_proprio", "rgb_wrist_proprio"],
            default=None,
            help="BinGrasp's observation (train: the recipe's rgb_wrist_proprio, --preset paper's "
            "rgb_proprio; eval: the model's)",
        )
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--device", default="auto")
        p.add_argument(
            "--threads",
            type=positive_int,
            default=None,
            help=f"torch threads (default: half the CPUs, 1 to 4; here {default_threads()})",
        )
        p.add_argument(
            "--no-progress",
            action="store_true",
            help="no progress bar (on a terminal) and no progress lines (elsewhere)",
        )

    t = sub.add_parser("train", help="train QT-Opt / Q2R-Opt / Q2F-Opt online or from a dataset")
    env_args(
        t,
        default_env=None,  # resolved by cmd_train
        env_help=f"Gymnasium env id (default: the env of --dataset or --pretrain, else "
        f"{DEFAULT_ENV})",
    )
    t.add_argument("--variant", choices=["qtopt", "q2r", "q2f"], default="q2f")
    t.add_argument("--risk", default=None, help='risk distortion, e.g. "wang(-0.75)", "cvar(0.4)"')
    t.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="cpu",
        help="cpu: the recipe measured for a CPU (Q2Opt's defaults; for BinGrasp also the wrist "
        "view and a warm start on recorded scripted episodes, q2opt/recipe.py); paper: the "
        "paper's settings and observation (batch 4096, kappa 0.002, Adam 1e-4, no warm start)",
    )
    t.add_argument("--timesteps", type=positive_int, default=MAIN_JOB["timesteps"])
    t.add_argument(
        "--exploration-steps",
        type=int,
        default=None,
        help="steps of the scripted exploration policy (algorithm default: 5000)",
    )
    t.add_argument("--batch-size", type=positive_int, default=None)
    t.add_argument("--buffer-size", type=positive_int, default=None)
    t.add_argument(
        "--learning-starts",
        type=int,
        default=None,
        help="env steps before the first gradient step (algorithm default: 1000)",
    )
    t.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="any other Q2Opt setting, e.g. --set kappa=0.002 'random_binary_probs=(0.5, 0.05)'",
    )
    t.add_argument("--n-envs", type=positive_int, default=1)
    t.add_argument("--eval-freq", type=positive_int, default=MAIN_JOB["eval_freq"])
    t.add_argument("--eval-episodes", type=positive_int, default=MAIN_JOB["eval_episodes"])
    t.add_argument("--final-episodes", type=positive_int, default=50)
    t.add_argument(
        "--checkpoint-freq",
        type=positive_int,
        default=None,
        help="env steps between checkpoints (default: the recipe's; BinGrasp's a tenth of "
        f"--timesteps, at most every 5000; else {CHECKPOINT_FREQ})",
    )
    t.add_argument(
        "--snapshot-from",
        type=int,
        default=None,
        metavar="N",
        help="also save the checkpoints from N env steps on as one model acting on their mean "
        "score (ensemble.zip, as q2opt ensemble does) and score it on the final episodes "
        "(default: the recipe's; BinGrasp's from the first checkpoint at a fifth of the run "
        "and at 10000 env steps, in runs of 15000 env steps or more)",
    )
    t.add_argument(
        "--no-snapshot",
        action="store_true",
        help="no snapshot ensemble: the last model alone is the final policy",
    )
    t.add_argument("--out", default=MAIN_JOB["out"])
    t.add_argument("--dataset", default=None, help="train offline from this Minari dataset id")
    t.add_argument("--gradient-steps", type=positive_int, default=1000)
    t.add_argument(
        "--pretrain",
        default=None,
        metavar="DATASET",
        help="online run whose replay starts with this Minari dataset's episodes, after "
        "--pretrain-steps offline gradient steps on them (its observation settings are the env's "
        "unless a flag says otherwise)",
    )
    t.add_argument(
        "--pretrain-steps",
        type=int,
        default=None,
        help="offline gradient steps on --pretrain or the recipe's dataset (default 1000)",
    )
    t.add_argument(
        "--pretrain-episodes",
        type=int,
        default=None,
        help="episodes of the recipe's warm-start dataset, recorded once under "
        "MINARI_DATASETS_PATH and reused (BinGrasp: 2000 scripted, 20%% random steps; "
        "0: no warm start, then the scripted hand-over of Q2Opt's defaults)",
    )
    t.add_argument(
        "--pretrain-workers",
        type=positive_int,
        default=_cpus(),
        help="env processes that record the recipe's dataset (default: the CPUs, here %(default)s)",
    )
    t.add_argument("--verbose", action="store_true", help="also print SB3's logger to stdout")
    add_distributed_arguments(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="print a saved model's success rate")
    e.add_argument("model", help="MODEL.zip saved by q2opt train or Q2Opt.save")
    env_args(e, default_env=None)
    e.add_argument("--episodes", type=positive_int, default=50)
    e.add_argument("--protocol", choices=["episodes", "without-replacement"], default="episodes")
    e.add_argument("--objects", type=positive_int, default=6, help="without-replacement: bin size")
    e.add_argument("--rounds", type=positive_int, default=5, help="without-replacement: rounds")
    e.set_defaults(func=cmd_eval)

    n = sub.add_parser(
        "ensemble",
        help="save several models (a run's checkpoints) as one that acts on their mean score",
        description="Save one model that acts on the mean score ψ of every critic of the given "
        "models (a snapshot ensemble of a run's checkpoints, docs/results.md 1ab); the last "
        "model's settings and env are kept. q2opt eval and Q2Opt.load take the result.",
    )
    n.add_argument(
        "models",
        nargs="+",
        help="MODEL.zip files and/or folders of SB3 checkpoints (<prefix>_<steps>_steps.zip: "
        "q2opt train's q2opt_..., SB3's rl_model_...), taken in env-step order",
    )
    n.add_argument(
        "--prefix",
        default=None,
        help="folders: the checkpoints' name prefix (default: the one the folder holds)",
    )
    n.add_argument(
        "--from",
        dest="start",
        type=int,
        default=0,
        metavar="N",
        help="folders: only checkpoints from this many env steps on (default %(default)s)",
    )
    n.add_argument("--out", required=True, help="where to save the ensemble (.zip)")
    n.add_argument("--device", default="auto")
    n.add_argument("--threads", type=positive_int, default=None, help="torch threads")
    n.set_defaults(func=cmd_ensemble)

    c = sub.add_parser("collect", help="record an episode dataset (Minari)")
    env_args(c)
    c.add_argument("--policy", default="scripted", help="scripted | oracle | random | MODEL.zip")
    c.add_argument("--epsilon", type=float, default=0.0)
    c.add_argument(
        "--random-binary-probs",
        type=float,
        nargs="+",
        default=None,
        metavar="P",
        help="on-probability of each binary action dim in random actions (BinGrasp: close "
        "terminate, e.g. 0.5 0.05); default uniform",
    )
    c.add_argument("--episodes", type=positive_int, required=True)
    c.add_argument("--dataset-id", required=True, help="e.g. bingrasp/scripted-v0")
    c.add_argument("--workers", type=positive_int, default=1)
    c.set_defaults(func=cmd_collect)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``q2opt`` command line ``argv`` (default: ``sys.argv[1:]``).

    :param argv: the arguments; empty: the README's main job
    :return: the exit status (0 ok, 2 a user error, 130 interrupted)
    """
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
            "--pretrain-episodes",
            str(MAIN_JOB["pretrain_episodes"]),
            "--pretrain-steps",
            str(MAIN_JOB["pretrain_steps"]),
            "--image-size",
            str(MAIN_JOB["image_size"]),
            "--seed",
            str(MAIN_JOB["seed"]),
            "--out",
            MAIN_JOB["out"],
        ]
        print(f"q2opt: running the main job: q2opt {' '.join(argv)}", flush=True)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    args.threads = args.threads or default_threads()
    _set_threads(args.threads)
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
