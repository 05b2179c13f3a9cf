"""Offline (batch) RL: train an SB3 off-policy model from a stored dataset, with no env step.

``Q2Opt.learn_offline`` calls :func:`learn_offline`; :func:`warm_start` starts an online run
from a dataset (its transitions in the replay, offline gradient steps first). This module knows
the model only through SB3's ``OffPolicyAlgorithm`` interface (duck typing): it does not import
:mod:`sb3_q2opt.q2opt`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import configure_logger
from tqdm.auto import tqdm

from sb3_q2opt.datasets.replay import DatasetReplay

if TYPE_CHECKING:
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

__all__ = ["learn_offline", "warm_start"]

SelfModel = TypeVar("SelfModel", bound="OffPolicyAlgorithm")


def _check_steps(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return int(value)


def learn_offline(
    model: SelfModel,
    dataset: Any,
    gradient_steps: int,
    callback: MaybeCallback = None,
    progress_bar: bool = False,
    *,
    chunk_size: int | None = None,
    log_interval: int = 1000,
    cache_bytes: int | str = "auto",
) -> SelfModel:
    """Train an SB3 off-policy model (``Q2Opt``) from a dataset, with no env step.

    Validates the dataset against ``model.observation_space`` / ``model.action_space`` first,
    then swaps a :class:`~sb3_q2opt.datasets.DatasetReplay` in as ``model.replay_buffer`` (the
    original is restored afterwards; it samples the model's n-step returns, ``n_steps``, as the
    model's own buffer does online) and calls
    ``model.train(gradient_steps=chunk, batch_size=model.batch_size)`` until ``gradient_steps``
    are done. ``model.num_timesteps`` is unchanged; callbacks get
    ``on_training_start``, one ``on_step`` per chunk (per gradient step by default when a
    callback is given, so ``EvalCallback(eval_freq=N)`` evaluates every N gradient steps; a False
    return stops training) and ``on_training_end``.

    :param model: the model to train (any SB3 ``OffPolicyAlgorithm`` whose ``train`` samples
        from ``self.replay_buffer``)
    :param dataset: a ``MinariDataset``, a dataset id or a dataset folder
    :param gradient_steps: number of gradient steps
    :param callback: SB3 callback(s)
    :param progress_bar: show a tqdm progress bar over gradient steps
    :param chunk_size: gradient steps per ``train`` call (default 1 with a callback, else 50)
    :param log_interval: dump the logger every this many gradient steps
    :param cache_bytes: frame cache budget of the sampler (see
        :class:`~sb3_q2opt.datasets.DatasetReplay`)
    :return: the model
    :raises ~sb3_q2opt.datasets.DatasetError: the dataset is unknown, corrupt, or does not fit
        the model
    :raises ValueError: ``gradient_steps`` or ``chunk_size`` is not an int >= 1
    """
    gradient_steps = _check_steps("gradient_steps", gradient_steps)
    if chunk_size is not None:
        chunk_size = _check_steps("chunk_size", chunk_size)
    seed = getattr(model, "seed", None)
    replay = DatasetReplay(  # opens and validates the dataset against the model's spaces
        dataset,
        model.observation_space,
        model.action_space,
        device=model.device,
        cache_bytes=cache_bytes,
        # a new stream per call: offset by the updates made, so training in chunks (an eval
        # between calls, a resumed run) does not draw the first chunk's batches again
        seed=None if seed is None else int(seed) + 7919 + int(getattr(model, "_n_updates", 0)),
        # the model's n-step returns (its buffer's n, or Q2Opt's n_steps), as online
        n_steps=int(getattr(model.replay_buffer, "n_steps", getattr(model, "n_steps", 1)) or 1),
        gamma=float(getattr(model, "gamma", 0.99)),
        # and its replay's switch sampling (Q2Opt's switch_share), as online
        switch_dims=tuple(getattr(model, "switch_dims", ())),
        switch_share=float(getattr(model, "switch_share", 0.0)),
        switch_rows=str(getattr(model, "switch_rows", "all")),
    )
    if getattr(model, "_logger", None) is None:
        model.set_logger(configure_logger(model.verbose, model.tensorboard_log, "offline", True))
    chunk = int(chunk_size or (1 if callback is not None else 50))
    cb = model._init_callback(callback, progress_bar=False)
    pbar = (
        tqdm(total=gradient_steps, desc=f"offline {replay.dataset.id}", unit="step")
        if progress_bar
        else None
    )
    saved = model.replay_buffer
    num_timesteps = model.num_timesteps
    model.replay_buffer = replay
    done = 0
    next_log = log_interval
    try:
        cb.on_training_start(locals(), globals())
        while done < gradient_steps:
            n = min(chunk, gradient_steps - done)
            model._update_current_progress_remaining(done, gradient_steps)
            model.train(gradient_steps=n, batch_size=model.batch_size)
            done += n
            if pbar is not None:
                pbar.update(n)
            if log_interval and done >= next_log:
                model.logger.record("offline/gradient_steps", done)
                model.logger.dump(step=done)
                next_log += log_interval
            cb.update_locals(locals())
            if not cb.on_step():
                break
        cb.on_training_end()
    finally:
        model.replay_buffer = saved
        model.num_timesteps = num_timesteps
        replay.close()
        if pbar is not None:
            pbar.close()
    return model


def warm_start(
    model: OffPolicyAlgorithm,
    dataset: Any,
    gradient_steps: int = 0,
    *,
    teacher: bool = True,
    progress_bar: bool = False,
) -> int:
    """Start an online run from a dataset, the paper's real-world recipe (offline data first,
    then on-policy data joins it): the dataset's transitions go into ``model.replay_buffer``,
    then the model takes ``gradient_steps`` offline gradient steps on the dataset
    (:func:`learn_offline`). Call it before ``model.learn(...)``; the replay then holds the
    dataset beside the model's own steps (a buffer smaller than the dataset keeps its last
    transitions, as any full SB3 buffer does).

    :param model: an SB3 off-policy model with an ``n_envs == 1`` replay buffer
    :param dataset: a ``MinariDataset``, a dataset id or a dataset folder
    :param gradient_steps: offline gradient steps after filling (0: none)
    :param teacher: mark the transitions as the exploration policy's (a model with
        ``n_steps_on="teacher"`` takes their n-step returns)
    :param progress_bar: a tqdm bar over the offline gradient steps
    :return: the number of transitions added
    :raises ~sb3_q2opt.datasets.DatasetError: the dataset is unknown, corrupt, or does not fit
        the model
    :raises ValueError: ``gradient_steps`` is not an int >= 0, or the buffer has several envs
    """
    if gradient_steps != 0:
        gradient_steps = _check_steps("gradient_steps", gradient_steps)
    replay = DatasetReplay(dataset, model.observation_space, model.action_space, device="cpu")
    try:
        added = replay.fill(model.replay_buffer, teacher=teacher)
    finally:
        replay.close()
    if gradient_steps:
        learn_offline(model, dataset, gradient_steps, progress_bar=progress_bar)
    return added
