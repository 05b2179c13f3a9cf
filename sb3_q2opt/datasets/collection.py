"""Recording episodes of an env as a dataset: :func:`collect`, in worker processes or in this one.

Named ``collection`` rather than ``collect``: a submodule named like the function it holds would
replace ``sb3_q2opt.datasets.collect`` (the function) by itself on its first direct import.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import pickle
import queue
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from tqdm.auto import tqdm

from sb3_q2opt.datasets.acting import (
    _Actor,
    _check_named_policy,
    _episode_seeds,
    _make_env,
    _parse_policy,
    _PolicySpec,
    _stored,
    _summary,
)
from sb3_q2opt.datasets.format import (
    INFO_KEYS,
    CollectionInterrupted,
    DatasetError,
    _DatasetWriter,
    _jsonable,
    _temp_episode_path,
    _write_episode_file,
)
from sb3_q2opt.protocol import binary_action_dims
from sb3_q2opt.rollout import check_binary_probs, random_action_fn

__all__ = ["collect"]

#: Env attributes recorded in the metadata's "q2opt/env" section when the env has them.
_ENV_ATTRS = (
    "image_size",
    "renderer",
    "object_set",
    "object_split",
    "object_seed",
    "max_steps",
    "gamma",
    "obs_mode",
    "binary_action_dims",
)
#: Of those, the ones also copied to the top of the "q2opt" section (a dataset's render setup).
_ENV_SETUP = ("image_size", "renderer", "object_set", "object_split", "object_seed")


def _die_with_parent() -> None:
    # Linux: have the kernel SIGKILL this worker when the collecting process dies (even by SIGKILL).
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: fall back on the parent-pid check per episode
        pass


def _worker_main(
    worker: int,
    parent_pid: int,
    env_id: str,
    env_kwargs: dict[str, Any],
    entry_point: Any,
    policy: _PolicySpec,
    epsilon: float,
    info_keys: tuple[str, ...],
    episode_dir: str,
    tasks: Any,
    results: Any,
) -> None:
    """A collection worker: runs its own env, writes each finished episode to a temp file."""
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is handled by the collecting process
    env = None
    try:
        env = _make_env(env_id, env_kwargs, entry_point)
        actor = _Actor(policy, env, epsilon)
        while True:
            task = tasks.get()
            if task is None or os.getppid() != parent_pid:
                break
            index, reset_seed, policy_seed = task
            episode = actor.run(reset_seed, policy_seed)
            stored = _stored(
                episode, info_keys, policy_seed=policy_seed, collection_index=index, worker=worker
            )
            path = _temp_episode_path(episode_dir, f"w{worker}-")
            _write_episode_file(path, stored)
            results.put(("episode", worker, (index, str(path)), _summary(episode)))
    except BaseException:  # noqa: BLE001 - report every failure to the collecting process
        results.put(("error", worker, traceback.format_exc(), None))
    finally:
        if env is not None:
            env.close()
        results.put(("done", worker, None, None))


def _collect_parallel(
    writer: _DatasetWriter,
    env_args: tuple[str, dict[str, Any], Any],
    spec: _PolicySpec,
    epsilon: float,
    info_keys: tuple[str, ...],
    schedule: list[tuple[int, int]],
    workers: int,
    on_committed: Callable[[dict[str, Any]], None],
) -> None:
    ctx = mp.get_context("spawn")  # no fork of a process that may hold torch / pybullet threads
    tasks = ctx.Queue()
    results = ctx.Queue()
    for j, (reset_seed, policy_seed) in enumerate(schedule):
        tasks.put((j, reset_seed, policy_seed))
    for _ in range(workers):
        tasks.put(None)
    procs = [
        ctx.Process(
            target=_worker_main,
            args=(
                w,
                os.getpid(),
                *env_args,
                spec,
                epsilon,
                info_keys,
                str(writer.episode_dir),
                tasks,
                results,
            ),
            daemon=True,
        )
        for w in range(workers)
    ]
    for p in procs:
        p.start()
    done = 0
    error: str | None = None
    # Episodes finish out of order; they are committed in schedule order (episode j becomes
    # episode j), so a dataset does not depend on which worker was faster: the same call gives
    # the same dataset, in the same order, with any number of workers.
    pending: dict[int, tuple[Path, dict[str, Any]]] = {}
    next_index = 0

    def commit(index: int) -> None:
        path, summary = pending.pop(index)
        writer.commit(path, summary["steps"])
        on_committed(summary)

    try:
        while done < workers:
            try:
                kind, worker, payload, summary = results.get(timeout=1.0)
            except queue.Empty:
                dead = [w for w, p in enumerate(procs) if not p.is_alive() and p.exitcode != 0]
                if dead and results.empty():
                    error = f"worker {dead[0]} died with exit code {procs[dead[0]].exitcode}"
                    break
                continue
            if kind == "episode":
                index, path = payload
                pending[index] = (Path(path), summary)
                while next_index in pending:
                    commit(next_index)
                    next_index += 1
            elif kind == "error":
                error = f"worker {worker} failed:\n{payload}"
                break
            else:
                done += 1
    finally:
        for index in sorted(pending):  # after a gap (a failed or interrupted run): keep them all
            commit(index)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        for q in (tasks, results):
            q.cancel_join_thread()
            q.close()
    if error is not None:
        raise DatasetError(
            f"collecting dataset {writer.dataset_id!r}: {error.strip().splitlines()[-1]} "
            f"(kept {writer.total_episodes} finished episodes)\n{error}"
        )


# --------------------------------------------------------------------------------------------- #
# collect
# --------------------------------------------------------------------------------------------- #


def _check_count(name: str, value: Any, dataset_id: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise DatasetError(f"dataset {dataset_id!r}: {name} must be an int >= 1, got {value!r}")
    return int(value)


def _env_metadata(env: gym.Env) -> dict[str, Any]:
    u = env.unwrapped
    return _jsonable({a: getattr(u, a) for a in _ENV_ATTRS if hasattr(u, a)})


def collect(
    env_id: str,
    *,
    env_kwargs: dict[str, Any] | None = None,
    policy: Any = "scripted",
    epsilon: float = 0.0,
    random_binary_probs: float | Sequence[float] | None = None,
    episodes: int,
    dataset_id: str,
    workers: int = 1,
    seed: int = 0,
    progress_bar: bool = True,
    data_path: str | os.PathLike | None = None,
    info_keys: tuple[str, ...] = INFO_KEYS,
    deterministic: bool = True,
    description: str | None = None,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> minari.MinariDataset:
    """Record ``episodes`` episodes of ``env_id`` as the Minari dataset ``dataset_id``.

    Each episode ``j`` resets the env with a seed and drives the policy (and epsilon draws) with
    a second seed, both a function of ``(seed, j)`` only: the same call gives the same episodes,
    in the same order, with any number of workers (episode ``j`` is committed as the dataset's
    ``j``-th once ``0..j-1`` are; its attribute ``collection_index`` is ``j``). So a replay
    filled from it, or offline training on it, is the same whoever recorded it.

    Every finished episode is on disk and the dataset loadable at any time; on Ctrl-C the
    collection stops, keeps what finished and raises :class:`CollectionInterrupted`.

    :param env_id: a registered Gymnasium id, e.g. ``"BinGrasp-v1"`` (after ``import grasp_gym``)
        or ``"grasp_gym:BinGrasp-v1"``
    :param env_kwargs: keyword arguments for ``gym.make`` (e.g. ``{"image_size": 64}``)
    :param policy: ``"random"`` (uniform actions), the name of one of the env's own controllers
        (its ``named_policies``, see :mod:`sb3_q2opt.protocol`: BinGrasp offers ``"scripted"``,
        the paper's exploration policy, and ``"oracle"``; a fresh one per episode), a path to a
        ``Q2Opt`` model ``.zip`` (loaded with ``Q2Opt.load``), or any object with SB3's
        ``predict`` (``workers > 1`` needs it picklable)
    :param epsilon: probability of replacing the policy's action by a uniformly random one
    :param random_binary_probs: in the random actions (``epsilon``'s and ``policy="random"``'s),
        the probability that each of the env's ``binary_action_dims`` is on, one value per
        dimension or one for all (e.g. BinGrasp's ``(0.5, 0.05)``: close as often as not,
        terminate rarely, as ``Q2Opt``'s exploration with the recipe); None: uniform samples,
        with which BinGrasp's terminate comes half the time
    :param episodes: number of episodes to record
    :param dataset_id: Minari id, ``(namespace/)name-v<version>``, e.g. ``"bingrasp/scripted-v0"``
    :param workers: number of env processes (1: collect in this process)
    :param seed: seed from which every episode's seeds are derived
    :param progress_bar: show a tqdm progress bar
    :param data_path: datasets root folder (default: ``MINARI_DATASETS_PATH``, else
        ``~/.minari/datasets``)
    :param info_keys: per-step info entries to keep (missing entries get a default value; a key
        the env never reports is not recorded)
    :param deterministic: passed to the policy's ``predict``
    :param description: free text stored in the metadata
    :param on_episode: called after each episode is on disk with its summary (``steps``,
        ``return``, ``success``) and the counts so far (``episodes``, ``total_steps``,
        ``successes``), e.g. to print progress where no progress bar shows
    :return: the dataset, as loaded by Minari
    :raises DatasetError: on bad arguments (naming the dataset), an existing dataset id, or a
        failing worker (the finished episodes are kept)
    """
    if not isinstance(env_id, str):
        raise DatasetError(f"dataset {dataset_id!r}: env_id must be a string, got {env_id!r}")
    episodes = _check_count("episodes", episodes, dataset_id)
    workers = _check_count("workers", workers, dataset_id)
    if not (isinstance(epsilon, (int, float)) and 0.0 <= float(epsilon) <= 1.0):
        raise DatasetError(f"dataset {dataset_id!r}: epsilon must be in [0, 1], got {epsilon!r}")
    epsilon = float(epsilon)
    info_keys = tuple(info_keys)
    env_kwargs = dict(env_kwargs or {})
    spec = _parse_policy(policy, dataset_id, deterministic)
    if spec.kind == "object" and workers > 1:
        try:
            pickle.dumps(spec.obj)
        except Exception as exc:  # noqa: BLE001
            raise DatasetError(
                f"dataset {dataset_id!r}: the policy object cannot be sent to worker processes "
                f"({exc}); use workers=1 or pass a model .zip path"
            ) from exc
    try:
        env = _make_env(env_id, env_kwargs)
    except Exception as exc:  # noqa: BLE001 - unknown id, bad kwargs: one clear message
        raise DatasetError(f"dataset {dataset_id!r}: cannot make env {env_id!r}: {exc}") from exc
    try:
        if spec.kind == "named":
            _check_named_policy(spec, env, env_id, dataset_id)
        try:  # what the workers' episodes would refuse, refused here first
            random_action_fn(env, random_binary_probs, np.random.default_rng(0))
        except ValueError as exc:
            raise DatasetError(f"dataset {dataset_id!r}: {exc}") from None
        probs = check_binary_probs(random_binary_probs, binary_action_dims(env))
        if probs is not None:
            spec.random_binary_probs = tuple(float(p) for p in probs)
        env_meta = _env_metadata(env)
        writer = _DatasetWriter(
            dataset_id,
            observation_space=env.observation_space,
            action_space=env.action_space,
            env_spec=env.spec,
            data_path=data_path,
            algorithm_name=spec.describe(),
            description=description,
            q2opt_metadata={
                "collector": "collect",
                "env_id": env_id,
                "env_kwargs": env_kwargs,
                "env": env_meta,
                **{k: env_meta.get(k) for k in _ENV_SETUP},
                "policy": spec.describe(),
                "epsilon": epsilon,
                "random_binary_probs": spec.random_binary_probs,
                "deterministic": spec.deterministic,
                "seed": seed,
                "episode_seeds": "SeedSequence(seed, spawn_key=(j,)).generate_state(2): "
                "[reset seed, policy seed]",
                "episodes_requested": episodes,
                "workers": workers,
                "info_keys": list(info_keys),
            },
        )
    except BaseException:
        env.close()
        raise
    # the workers make their own envs; the entry point lets them register the id (see _make_env)
    entry_point = getattr(env.spec, "entry_point", None)
    if workers > 1:
        env.close()
    schedule = _episode_seeds(seed, episodes)
    pbar = tqdm(total=episodes, desc=f"collect {dataset_id}", unit="ep") if progress_bar else None
    stats = {"steps": 0, "successes": 0, "ended": 0}

    def on_committed(summary: dict[str, Any]) -> None:
        stats["steps"] += summary["steps"]
        stats["ended"] += 1
        stats["successes"] += int(bool(summary["success"]))
        if pbar is not None:
            pbar.update(1)
            pbar.set_postfix(
                steps=stats["steps"], success=f"{stats['successes'] / stats['ended']:.2f}"
            )
        if on_episode is not None:
            on_episode(
                {
                    **summary,
                    "episodes": stats["ended"],
                    "total_steps": stats["steps"],
                    "successes": stats["successes"],
                }
            )

    started = time.perf_counter()
    status = "failed"
    try:
        if workers == 1:
            try:
                actor = _Actor(spec, env, epsilon)
                for j, (reset_seed, policy_seed) in enumerate(schedule):
                    episode = actor.run(reset_seed, policy_seed)
                    writer.write_episode(
                        _stored(
                            episode,
                            info_keys,
                            policy_seed=policy_seed,
                            collection_index=j,
                            worker=0,
                        )
                    )
                    on_committed(_summary(episode))
            finally:
                env.close()
        else:
            _collect_parallel(
                writer,
                (env_id, env_kwargs, entry_point),
                spec,
                epsilon,
                info_keys,
                schedule,
                workers,
                on_committed,
            )
        status = "complete"
    except KeyboardInterrupt:
        status = "interrupted"
        raise CollectionInterrupted(
            f"collection of dataset {dataset_id!r} interrupted: kept {writer.total_episodes} "
            f"finished episodes ({writer.total_steps} steps) in {writer.dataset_dir}",
            dataset_id,
            writer.total_episodes,
        ) from None
    finally:
        writer.finish(status, elapsed_s=time.perf_counter() - started)
        if pbar is not None:
            pbar.close()
    return writer.dataset()
