"""``DistributedQ2Opt``: the driver that owns the roles, keeps the counts and returns a ``Q2Opt``.

Inline mode (``inline=True``) runs one collector, one updater and the learner in this process in
a fixed order: an episode whenever the rate limiter admits an insert, then as many labelled
gradient steps as it admits. Same seed, same run. It is the reference the Ray mode is checked
against, and what a machine without Ray can run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import configure_logger

from sb3_q2opt.distributed.callbacks import as_callback, step_callbacks
from sb3_q2opt.distributed.progress import RunProgress
from sb3_q2opt.distributed.ratelimit import SampleToInsertRatio
from sb3_q2opt.distributed.replay import EpisodeReplay
from sb3_q2opt.distributed.roles import Collector, EnvSpec, Learner, Updater
from sb3_q2opt.q2opt import Q2Opt

__all__ = ["DistributedQ2Opt"]

# Q2Opt's own defaults for the settings the driver reads (the rest go to the roles unchanged)
_DEFAULTS = {"batch_size": 64, "buffer_size": 100_000, "learning_starts": 1000, "train_freq": 1}


def _count(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return int(value)


class DistributedQ2Opt:
    """
    Q2-Opt / QT-Opt trained by separate collectors, Bellman updaters and a learner.

    :param policy: as for :class:`~sb3_q2opt.Q2Opt` ("CnnPolicy", "MultiInputPolicy", ...)
    :param env: a registered env id (envs are built inside each collector, never pickled)
    :param env_kwargs: its ``gym.make`` keyword arguments
    :param collectors: K, collectors (one env each)
    :param bellman_updaters: M, Bellman updaters
    :param inline: run K = M = 1 in this process, no Ray (reproducible for a seed)
    :param samples_per_insert: transitions sampled per transition inserted (None: as
        single-process Q2Opt, ``batch_size · gradient_steps / train_freq``)
    :param error_buffer: the rate limiter's slack in transitions (None: see
        :class:`~sb3_q2opt.distributed.ratelimit.SampleToInsertRatio`; one insert is an episode
        of at most the env's TimeLimit, else its own ``max_steps``, else 100 steps)
    :param weight_sync_steps: gradient steps between weight publications; collectors and
        updaters act on the newest published version
    :param rebuild_env_every: a collector rebuilds its env every this many episodes (None: never),
        in its own process (for envs whose memory a new instance frees)
    :param restart_collectors_every: a collector's process is restarted (Ray's actor restart, a
        new incarnation) after this many episodes (None: never): what gives back memory that
        only the process's end frees, as pybullet's per-body share (docs/distributed.md)
    :param seed: the run's seed
    :param address: a Ray cluster ("auto", "HOST:PORT", "ray://..."); None starts a local Ray
        instance sized for this machine (or uses one this process already started)
    :param run_dir: where the learner's checkpoint, the episode database and the run's counts
        go (None: a new temporary folder); a folder of an earlier run resumes it
    :param checkpoint_every: gradient steps between learner checkpoints (what a lost learner
        loses at most)
    :param max_batches_in_flight: sampled / labelled / queued batches at once (bounds the
        object store: ~85 MB a batch of 64 at 472×472)
    :param timeout: seconds any wait (a blocked insert or sample, a stalled run) lasts before it
        is answered or reported
    :param q2opt_kwargs: every other :class:`~sb3_q2opt.Q2Opt` setting (variant, risk, ...)
    :raises ValueError: counts below 1, ``inline`` with K or M above 1, or an env id that does
        not exist (found here, not in a worker later)
    """

    def __init__(
        self,
        policy: Any,
        env: str,
        env_kwargs: dict[str, Any] | None = None,
        collectors: int = 1,
        bellman_updaters: int = 1,
        inline: bool = False,
        samples_per_insert: float | None = None,
        error_buffer: float | None = None,
        weight_sync_steps: int = 20,
        rebuild_env_every: int | None = None,
        restart_collectors_every: int | None = None,
        seed: int | None = None,
        address: str | None = None,
        run_dir: str | None = None,
        checkpoint_every: int = 500,
        max_batches_in_flight: int = 6,
        timeout: float = 30.0,
        **q2opt_kwargs: Any,
    ) -> None:
        self.collectors = _count("collectors", collectors)
        self.bellman_updaters = _count("bellman_updaters", bellman_updaters)
        self.weight_sync_steps = _count("weight_sync_steps", weight_sync_steps)
        self.checkpoint_every = _count("checkpoint_every", checkpoint_every)
        self.max_batches_in_flight = _count("max_batches_in_flight", max_batches_in_flight, low=2)
        if not isinstance(timeout, int | float) or not timeout > 0:
            raise ValueError(f"timeout must be a number of seconds > 0, got {timeout!r}")
        self.timeout = float(timeout)
        self.address, self.run_dir = address, run_dir
        if rebuild_env_every is not None:
            _count("rebuild_env_every", rebuild_env_every)
        if restart_collectors_every is not None:
            _count("restart_collectors_every", restart_collectors_every)
            if inline:
                raise ValueError(
                    "restart_collectors_every restarts collector processes: an inline run has "
                    "none (use rebuild_env_every, or leave inline off)"
                )
        self.restart_collectors_every = restart_collectors_every
        if inline and (self.collectors > 1 or self.bellman_updaters > 1):
            raise ValueError(
                f"inline runs one collector and one updater; got collectors={collectors}, "
                f"bellman_updaters={bellman_updaters} (leave inline off to use Ray)"
            )
        if not isinstance(env, str):
            raise ValueError(
                f"env must be a registered env id (each collector builds its own), got {env!r}"
            )
        self.policy, self.inline, self.seed = policy, bool(inline), seed
        self.rebuild_env_every = rebuild_env_every
        self.settings = dict(q2opt_kwargs)
        n_critics = (self.settings.get("policy_kwargs") or {}).get("n_critics", 1)
        if n_critics != 1:
            raise ValueError(
                f"policy_kwargs n_critics={n_critics!r}: the distributed run trains one critic "
                "(its updaters label batches for the learner's); train an ensemble with Q2Opt"
            )
        get = {k: self.settings.get(k, v) for k, v in _DEFAULTS.items()}
        self.batch_size = _count("batch_size", get["batch_size"])
        self.buffer_size = _count("buffer_size", get["buffer_size"])
        self.learning_starts = _count("learning_starts", get["learning_starts"], low=0)
        train_freq = get["train_freq"]
        if not isinstance(train_freq, int | np.integer):
            raise ValueError(
                f"the distributed run counts train_freq in env steps (an int), got {train_freq!r}"
            )
        gradient_steps = self.settings.get("gradient_steps", 1)
        if samples_per_insert is None:
            samples_per_insert = self.batch_size * max(int(gradient_steps), 1) / int(train_freq)
        if not self.inline:
            # Ray missing, or an address that cannot be reached: one line, here, not later
            from sb3_q2opt.distributed.ray_driver import check_address  # needs q2opt[ray]

            check_address(address)
        self.spec = EnvSpec(env, dict(env_kwargs or {})).probe()
        # a Q2Opt built here checks every other setting now, with the messages Q2Opt gives
        self._check = Learner(self.spec, policy, self.settings, seed)
        max_steps = self.spec.episode_limit or 100
        self.limiter = SampleToInsertRatio(
            samples_per_insert,
            min_size_to_sample=max(self.learning_starts, 1),
            error_buffer=error_buffer,
            max_insert=int(max_steps),
            max_sample=self.batch_size,
        )
        # version 0 of a new Ray run, published by the driver before any actor starts (the
        # learner takes these networks): collectors need not wait for the learner's start
        self.initial_weights = None if self.inline else self._check.initial_weights()
        self.num_timesteps = 0
        self.episodes = 0
        self.stats: dict[str, Any] = {}
        self.actors: dict[str, Any] = {}  # the Ray actors while learn() runs
        self.model: Q2Opt | None = None

    # ---------------------------------------------------------------- inline mode

    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: float = 30.0,
        progress_bar: bool = False,
        progress_lines: Callable[[str], None] | None = None,
    ) -> Q2Opt:
        """
        Train for ``total_timesteps`` env steps (counted over all collectors).

        :param total_timesteps: env steps
        :param callback: SB3 callbacks, called after every inserted episode with the learner's
            model (e.g. ``EvalCallback``)
        :param log_interval: seconds between log dumps (the learner model's SB3 logger) and
            between progress lines
        :param progress_bar: a progress bar (tqdm.rich, as SB3's ``learn(progress_bar=True)``)
            showing env steps/s, gradient steps/s, the achieved samples per insert, the weights
            lag of collectors and updaters, and restarts
        :param progress_lines: where a progress line with the same numbers goes every
            ``log_interval`` seconds and at the end (e.g. ``print``, for logs that are not a
            terminal; None: no lines)
        :return: the learner's :class:`~sb3_q2opt.Q2Opt` model (``.save()``, ``Q2Opt.load``,
            ``evaluate_policy`` as usual; its env is None: ``set_env`` one to train on)
        """
        total = _count("total_timesteps", total_timesteps)
        if not self.inline:
            from sb3_q2opt.distributed.ray_driver import learn_with_ray  # needs q2opt[ray]

            return learn_with_ray(self, total, callback, log_interval, progress_bar, progress_lines)
        return self._learn_inline(total, callback, log_interval, progress_bar, progress_lines)

    def learn_offline(
        self,
        dataset: str,
        gradient_steps: int,
        callback: MaybeCallback = None,
        data_path: str | None = None,
        log_interval: float = 30.0,
        progress_bar: bool = False,
        progress_lines: Callable[[str], None] | None = None,
    ) -> Q2Opt:
        """
        Batch RL from a Minari dataset on Ray: its episodes in the replay, the Bellman updaters
        labelling batches for the learner (the paper's offline set-up); no env step.

        :param dataset: a dataset id (any Minari dataset of this env's spaces)
        :param gradient_steps: gradient steps
        :param callback: SB3 callbacks, once per gradient step
        :param data_path: datasets root (default: Minari's)
        :param log_interval: seconds between log dumps and between progress lines
        :param progress_bar: a progress bar with gradient steps/s, the updaters' weights lag
            and restarts
        :param progress_lines: where a progress line goes every ``log_interval`` seconds
        :return: the learner's :class:`~sb3_q2opt.Q2Opt` model
        :raises ValueError: inline mode (use ``Q2Opt.learn_offline`` in one process)
        """
        steps = _count("gradient_steps", gradient_steps)
        if self.inline:
            raise ValueError("inline offline training is Q2Opt.learn_offline; leave inline off")
        from sb3_q2opt.distributed.ray_driver import learn_offline_with_ray  # needs q2opt[ray]

        return learn_offline_with_ray(
            self, dataset, steps, data_path, callback, log_interval, progress_bar, progress_lines
        )

    def _learn_inline(
        self,
        total: int,
        callback: MaybeCallback,
        log_interval: float,
        progress_bar: bool = False,
        progress_lines: Callable[[str], None] | None = None,
    ) -> Q2Opt:
        learner = self._check
        model = learner.model
        seed = self.seed
        collector = Collector(
            self.spec,
            self.policy,
            self.settings,
            0,
            0,
            seed,
            rebuild_every=self.rebuild_env_every,
        )
        updater = Updater(self.spec, self.policy, self.settings, None if seed is None else seed + 1)
        replay = EpisodeReplay(self.buffer_size)
        rng = np.random.default_rng(seed)
        weights = learner.initial_weights()
        collector.set_weights(weights)
        updater.set_weights(weights)
        model._setup_learn(total, None, True, "DistributedQ2Opt", False)
        if not model._custom_logger:  # the caller's logger (e.g. q2opt train's csv) stays
            model.set_logger(
                configure_logger(
                    self.settings.get("verbose", 0),
                    self.settings.get("tensorboard_log"),
                    "DistributedQ2Opt",
                    True,
                )
            )
        cb = as_callback(callback, model)
        cb.on_training_start(locals(), globals())
        start, last_log = time.time(), time.time()
        progress = RunProgress(
            total, "env steps", bar=progress_bar, write=progress_lines, every_s=log_interval
        )

        def values() -> dict[str, Any]:
            elapsed = max(time.time() - start, 1e-9)
            return {
                "env_steps_per_s": self.num_timesteps / elapsed,
                "gradient_steps_per_s": learner.gradient_steps / elapsed,
                "samples_per_insert": self.limiter.sampled / max(self.limiter.inserted, 1),
                "collector_weights_lag": learner.published - collector.version,
                "updater_weights_lag": learner.published - updater.version,
                "restarts": 0,
                "episodes": self.episodes,
            }

        try:
            while self.num_timesteps < total:
                if self.limiter.can_insert():
                    before, successes = self.num_timesteps, []
                    for episode in collector.run_episodes(1, self.num_timesteps):
                        if replay.add_episode(episode):
                            self.limiter.insert(len(episode))
                            self.num_timesteps += len(episode)
                            self.episodes += 1
                            successes.append(episode.success)
                    _, go_on = step_callbacks(cb, model, before, self.num_timesteps, successes)
                    if not go_on:
                        break
                while self.limiter.can_sample(self.batch_size):
                    labelled = updater.label(replay.sample(self.batch_size, rng))
                    self.limiter.sample(self.batch_size)
                    learner.fit(labelled)
                    if learner.gradient_steps % self.weight_sync_steps == 0:
                        weights = learner.weights(self.num_timesteps)
                        collector.set_weights(weights)
                        updater.set_weights(weights)
                if time.time() - last_log >= log_interval:
                    self._log(model, learner, start)
                    last_log = time.time()
                progress.advance(self.num_timesteps)
                if progress.due():
                    progress.update(self.num_timesteps, values())
            progress.close(values(), self.num_timesteps)
        finally:
            progress.close()
            collector.close()
            cb.on_training_end()
        self._log(model, learner, start)
        self.model = self._result(learner)
        return self.model

    def _log(self, model: Q2Opt, learner: Learner, start: float) -> None:
        elapsed = max(time.time() - start, 1e-9)
        log = model.logger
        log.record("time/total_timesteps", self.num_timesteps)
        log.record("distributed/env_steps_per_s", self.num_timesteps / elapsed)
        log.record("distributed/gradient_steps", learner.gradient_steps)
        log.record("distributed/gradient_steps_per_s", learner.gradient_steps / elapsed)
        spi = self.limiter.sampled / max(self.limiter.inserted, 1)
        log.record("distributed/samples_per_insert", spi)
        log.record("distributed/episodes", self.episodes)
        for key, values in learner.stats.items():
            if values:
                log.record(f"train/{key}", float(np.mean(values)))
        learner.stats.clear()
        log.dump(self.num_timesteps)

    def _result(self, learner: Learner) -> Q2Opt:
        """The learner's model with the run's settings (not the role's never-train ones)."""
        model = learner.model
        model.num_timesteps = self.num_timesteps
        model.buffer_size = self.buffer_size
        model.learning_starts = self.learning_starts
        model.optimize_memory_usage = bool(self.settings.get("optimize_memory_usage", False))
        if "n_steps" in self.settings:
            model.n_steps = int(self.settings["n_steps"])
        model.env = None
        return model
