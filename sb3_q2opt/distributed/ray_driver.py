"""The Ray mode of :class:`~sb3_q2opt.distributed.DistributedQ2Opt`: actors, the driver loop,
faults, checkpoints and resume.

The driver holds only references and small dicts: episodes go from collectors to the replay,
batches from the replay to updaters to the learner, as references the driver passes on. What is
in flight is capped (one call per collector, ``max_batches_in_flight`` batches). A dead actor's
call raises in the driver; Ray restarts the actor (``max_restarts``) and the driver sends the
work again: a collector's unfinished episode is lost and never counted; an updater's batch is
labelled again by another; a learner continues from its checkpoint; a replay rebuilds itself
from the episode database.
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
import uuid
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

try:
    import ray
except ImportError as err:  # pragma: no cover - the message is the point
    raise ImportError(
        "the distributed mode needs Ray: pip install 'q2opt[ray]' (or pip install 'ray==2.61.0')"
    ) from err

from stable_baselines3.common.utils import configure_logger

from sb3_q2opt.distributed.actors import (
    CollectorActor,
    LearnerActor,
    ReplayActor,
    UpdaterActor,
    WeightStoreActor,
    checkpoint_path,
)
from sb3_q2opt.distributed.callbacks import as_callback, step_callbacks
from sb3_q2opt.distributed.database import EpisodeDatabase
from sb3_q2opt.distributed.roles import Weights

if TYPE_CHECKING:
    from sb3_q2opt.distributed.driver import DistributedQ2Opt
    from sb3_q2opt.q2opt import Q2Opt

__all__ = ["check_address", "init_ray", "learn_offline_with_ray", "learn_with_ray"]

RUN_FILE = "run.json"
DATASET_ID = "run/episodes-v0"
_DIED = (ray.exceptions.RayActorError, ray.exceptions.ObjectLostError)


def init_ray(
    address: str | None, num_cpus: int, object_store_memory: int, log_to_driver: bool = True
) -> bool:
    """Connect to Ray: the cluster at ``address``, or a local instance started here.

    :return: whether this call started Ray (then the run shuts it down)
    :raises ValueError: an address that cannot be reached, in one line
    """
    if ray.is_initialized():
        return False
    if address is None:
        # Ray nices its workers to 15 by default: beside any busy process (another training
        # run) an actor then starves (importing torch took 40 s instead of 2 on 2 busy cores)
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(
            address="local",  # a new instance, even where a stale cluster file names another
            num_cpus=num_cpus,
            include_dashboard=False,
            object_store_memory=object_store_memory,
            configure_logging=False,
            log_to_driver=log_to_driver,
        )
        return True
    try:
        ray.init(address=address, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"cannot reach a Ray cluster at address={address!r}: {first}") from None
    return True


def check_address(address: str | None) -> None:
    """Fail in seconds, in one line, where ``ray.init`` would wait minutes for a GCS that is
    not there."""
    if address is None or address == "auto":
        return  # Ray itself says at once that no local instance runs
    hostport = address.split("://", 1)[-1].rsplit("/", 1)[0]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"address={address!r}: give 'auto', 'HOST:PORT' or 'ray://HOST:PORT'")
    try:
        with socket.create_connection((host, int(port)), timeout=5.0):
            pass
    except OSError as err:
        raise ValueError(
            f"cannot reach a Ray cluster at address={address!r}: {err.strerror or err}"
        ) from None


def _started(
    actors: dict[str, Any], timeout: float, clock: float | None = None
) -> dict[str, float]:
    """Wait until every actor has started (all at once); a constructor that raised (an env that
    cannot be built in a worker, a bad setting) is one clear error here, not a stall later.

    :param clock: a ``time.perf_counter()`` reading (None: this call's start)
    :return: for each actor, the seconds from ``clock`` until it was ready
    """
    clock = time.perf_counter() if clock is None else clock
    pending = {actor.__ray_ready__.remote(): name for name, actor in actors.items()}
    ready: dict[str, float] = {}
    deadline = time.perf_counter() + timeout
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1, timeout=deadline - time.perf_counter())
        if not done:
            late = ", ".join(pending.values())
            raise RuntimeError(f"{late} did not start within {timeout:.0f} s")
        for ref in done:
            name = pending.pop(ref)
            try:
                ray.get(ref)
            except ray.exceptions.RayActorError as err:
                raise RuntimeError(f"{name} failed to start: {_first_line(err)}") from None
            ready[name] = time.perf_counter() - clock
    return ready


class _Actors:
    """The run's actors, created all at once (none waits for another to start: on a small
    machine their starts, each a Python process importing torch, are most of the time to the
    first gradient step). Every role but the store restarts when it dies; roles find the store
    and the replay by name.

    :param initial: weights the store holds before any actor starts (a new run: the driver's
        version 0, so collectors need not wait for the learner to start)
    """

    def __init__(
        self,
        run: DistributedQ2Opt,
        collectors: int,
        replay_args: tuple,
        checkpoint_dir: str | None,
        incarnation_base: int,
        initial: Weights | None = None,
    ) -> None:
        restart = {"max_restarts": -1, "max_task_retries": 0}
        tag = uuid.uuid4().hex[:8]
        names = {"store": f"q2opt-store-{tag}", "replay": f"q2opt-replay-{tag}"}
        policy, settings, seed, timeout = run.policy, run.settings, run.seed, run.timeout
        self.spec = run.spec
        self.store = WeightStoreActor.options(num_cpus=0, name=names["store"]).remote(
            incarnation_base
        )
        if initial is not None:
            self.store.publish.remote(initial.to_dict())
        # the collectors first: their start, then learning_starts env steps, is the critical path
        self.collectors = [
            CollectorActor.options(num_cpus=1, **restart).remote(
                i,
                self.spec,
                policy,
                settings,
                seed,
                names["replay"],
                names["store"],
                run.rebuild_env_every,
                timeout=timeout,
            )
            for i in range(collectors)
        ]
        self.replay = ReplayActor.options(num_cpus=0, name=names["replay"], **restart).remote(
            *replay_args
        )
        self.learner = LearnerActor.options(num_cpus=1, **restart).remote(
            self.spec,
            policy,
            settings,
            seed,
            names["store"],
            run.weight_sync_steps,
            checkpoint_dir,
            run.checkpoint_every,
        )
        self.updaters = [
            UpdaterActor.options(num_cpus=1, **restart).remote(
                j, self.spec, policy, settings, seed, names["store"], timeout=timeout
            )
            for j in range(run.bellman_updaters)
        ]

    def named(self) -> dict[str, Any]:
        """Every actor by a name for messages, the store first."""
        return {
            "the weight store": self.store,
            "the replay": self.replay,
            "the learner": self.learner,
            **{f"collector {i}": c for i, c in enumerate(self.collectors)},
            **{f"updater {j}": u for j, u in enumerate(self.updaters)},
        }

    def handles(self) -> dict[str, Any]:
        """The live handles, for callbacks that watch or fault-inject (tests)."""
        return {
            "store": self.store,
            "replay": self.replay,
            "learner": self.learner,
            "collectors": self.collectors,
            "updaters": self.updaters,
        }

    def kill(self) -> None:
        for actor in [*self.collectors, *self.updaters, self.learner, self.replay, self.store]:
            ray.kill(actor, no_restart=True)


def _first_line(err: BaseException) -> str:
    """The last line of the innermost traceback (the exception itself), for one-line errors."""
    lines = [line for line in str(err).strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else type(err).__name__


def _run_record(run: DistributedQ2Opt) -> dict[str, Any]:
    return {
        "env_id": run.spec.env_id,
        "env_kwargs": run.spec.env_kwargs,
        "variant": run.settings.get("variant", "q2f"),
        "policy": run.policy if isinstance(run.policy, str) else "custom",
    }


def _check_resume(run_dir: Path, record: dict[str, Any]) -> dict[str, Any] | None:
    """The saved record of an earlier run in ``run_dir`` (None: a new run there)."""
    path = run_dir / RUN_FILE
    if not path.exists():
        if run_dir.exists() and any(run_dir.iterdir()):
            raise ValueError(
                f"run_dir {str(run_dir)!r} is not empty and holds no {RUN_FILE}: not a "
                "checkpoint of a distributed run; give a new or empty folder"
            )
        return None
    try:
        saved = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"run_dir {str(run_dir)!r}: unreadable {RUN_FILE} ({err})") from None
    for key in ("env_id", "env_kwargs", "variant", "policy"):
        if json.dumps(saved.get(key), sort_keys=True) != json.dumps(record[key], sort_keys=True):
            raise ValueError(
                f"run_dir {str(run_dir)!r} belongs to another run: its {key} is "
                f"{saved.get(key)!r}, this run's {record[key]!r}"
            )
    return saved


def _write_record(run_dir: Path, record: dict[str, Any]) -> None:
    tmp = run_dir / f".{RUN_FILE}.tmp"
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(tmp, run_dir / RUN_FILE)


class _Counters:
    def __init__(self) -> None:
        self.restarts = {"collector": 0, "updater": 0, "learner": 0, "replay": 0}
        self.env_errors = 0
        self.relabelled = 0
        self.gradient_steps = 0
        self.successes: deque[bool] = deque(maxlen=100)
        self.collector_versions: dict[int, int] = {}
        self.updater_versions: deque[int] = deque(maxlen=50)


def learn_with_ray(run: DistributedQ2Opt, total: int, callback: Any, log_interval: float) -> Q2Opt:
    """Train ``run`` for ``total`` env steps on Ray actors; returns the learner's model.

    ``run.stats["timeline"]`` says where the time to the first gradient step went: seconds from
    this call to Ray's start, each actor's start, the first inserted episode, ``learning_starts``
    inserted, and the first gradient step.
    """
    t0 = time.perf_counter()
    record = _run_record(run)
    given = Path(run.run_dir) if run.run_dir else None
    saved = None if given is None else _check_resume(given, record)  # before anything starts
    k, m = run.collectors, run.bellman_updaters
    started = init_ray(run.address, max(os.cpu_count() or 1, k + m + 1), 2 * 1024**3)
    timeline: dict[str, Any] = {"ray_init": time.perf_counter() - t0}
    run_dir = given or Path(tempfile.mkdtemp(prefix="q2opt-run-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    learner_model = run._check.model
    spec, settings, seed = run.spec, run.settings, run.seed
    db_kwargs = {
        "dataset_id": DATASET_ID,
        "env_observation_space": spec.observation_space,
        "action_space": spec.action_space,
        "algorithm_observation_space": learner_model.observation_space,
        "data_path": str(run_dir / "datasets"),
        "metadata": {"env_id": spec.env_id, "variant": record["variant"]},
    }
    incarnation_base = 0
    if saved is not None:
        db = EpisodeDatabase(**db_kwargs)
        ids = db.episode_ids()
        incarnation_base = 1 + max((i[1] for i in ids), default=-1)
    lim = run.limiter
    limiter_kwargs = {
        "samples_per_insert": lim.samples_per_insert,
        "min_size_to_sample": lim.min_size_to_sample,
        "error_buffer": lim.error_buffer,
        "max_insert": lim.max_insert,
        "max_sample": lim.max_sample,
    }
    fresh = saved is None and not checkpoint_path(run_dir).is_file()
    actors = _Actors(
        run,
        k,
        (run.buffer_size, limiter_kwargs, db_kwargs, run.timeout),
        str(run_dir),
        incarnation_base,
        initial=run.initial_weights if fresh else None,
    )
    store, replay, learner = actors.store, actors.replay, actors.learner
    collectors, updaters = actors.collectors, actors.updaters
    # the live handles, for callbacks that watch or fault-inject (tests); cleared at the end
    run.actors = actors.handles()
    named = actors.named()
    collect: dict[Any, int] = {}

    def submit_collect(i: int) -> None:
        collect[collectors[i].collect.remote(run.num_timesteps)] = i

    up: dict[str, float] = {}
    try:
        if saved is None:  # a new run: nothing inserted yet, the collectors act at once
            stats = {"inserted": 0, "episodes": 0}
        else:  # a resumed run's counts come from the replay (rebuilt from its database)
            up = _started(
                {n: named[n] for n in ("the weight store", "the replay")}, run.timeout * 4, t0
            )
            stats = ray.get(replay.stats.remote())
        run.num_timesteps = int(stats["inserted"])
        run.episodes = int(stats["episodes"])
        for i in range(k):  # they act while the other actors are still starting
            submit_collect(i)
    except BaseException:
        run.actors = {}
        actors.kill()
        if started:
            ray.shutdown()
        raise
    _write_record(run_dir, {**record, "num_timesteps": run.num_timesteps})
    if not learner_model._custom_logger:  # the caller's logger (e.g. q2opt train's csv) stays
        learner_model.set_logger(
            configure_logger(
                settings.get("verbose", 0), settings.get("tensorboard_log"), "Ray", True
            )
        )
    cb = as_callback(callback, learner_model)
    total_timesteps = total  # noqa: F841 - in locals() for callbacks (SB3's ProgressBarCallback)
    cb.on_training_start(locals(), globals())
    counters = _Counters()
    labels: dict[Any, tuple[Any, Any, int]] = {}  # status ref -> (batch ref, labelled, tries)
    ready: deque[Any] = deque()  # labelled refs waiting for the learner
    fits: deque[Any] = deque()
    sample_seed = 0 if seed is None else int(seed) * 1_000_003
    next_updater = 0
    start = last_log = last_progress = time.time()
    version_seen = -1
    batch = run.batch_size
    counted = run.num_timesteps  # env steps the callbacks have seen
    finished: list[bool | None] = []  # episodes since the callbacks last ran

    def submit_label(batch_ref: Any, tries: int = 0) -> None:
        nonlocal next_updater
        j = next_updater % m
        next_updater += 1
        status, labelled = updaters[j].label.options(num_returns=2).remote(batch_ref)
        labels[status] = (batch_ref, labelled, tries)

    def in_flight() -> int:
        return len(labels) + len(ready) + len(fits)

    try:
        up.update(_started({n: a for n, a in named.items() if n not in up}, run.timeout * 4, t0))
        timeline["actors_ready"] = up
        while run.num_timesteps < total:
            while in_flight() < run.max_batches_in_flight and len(fits) < 2:
                if ready:
                    fits.append(learner.fit.remote(ready.popleft(), run.num_timesteps))
                elif len(labels) < 2 * m:
                    sample_seed += 1
                    submit_label(replay.sample.remote(batch, sample_seed))
                else:
                    break
            done, _ = ray.wait(
                [*collect, *labels, *fits], num_returns=1, timeout=1.0, fetch_local=True
            )
            for ref in done:
                if ref in collect:
                    i = collect.pop(ref)
                    try:
                        out = ray.get(ref)
                    except _DIED:
                        counters.restarts["collector"] += 1
                        out = None
                    except ray.exceptions.RayTaskError as err:
                        raise RuntimeError(
                            f"collector {i}'s env keeps failing: {err.cause!r}"
                        ) from None
                    if out is not None:
                        counters.env_errors += out["env_error"] is not None
                        counters.collector_versions[i] = out["version"]
                        if out["inserted"] is not None:
                            run.num_timesteps = max(run.num_timesteps, int(out["inserted"]))
                            timeline.setdefault("first_episode", time.perf_counter() - t0)
                            if run.num_timesteps >= run.learning_starts:
                                timeline.setdefault("learning_starts", time.perf_counter() - t0)
                            counters.successes.extend(
                                bool(s) for s in out["successes"] if s is not None
                            )
                            finished.extend(out["successes"])
                            run.episodes += len(out["successes"])
                            last_progress = time.time()
                    if run.num_timesteps < total:
                        submit_collect(i)
                elif ref in labels:
                    batch_ref, labelled, tries = labels.pop(ref)
                    try:
                        status = ray.get(ref)
                    except (*_DIED, ray.exceptions.RayTaskError):
                        # an updater died (or the replay under the batch's sample): the same
                        # batch is labelled again by the next updater, once
                        counters.restarts["updater"] += 1
                        if tries == 0:
                            counters.relabelled += 1
                            submit_label(batch_ref, tries + 1)
                        continue
                    if status is None:  # the replay's sample timed out, or it restarted
                        continue
                    counters.updater_versions.append(status)
                    ready.append(labelled)
                else:
                    fits.remove(ref)
                    try:
                        out = ray.get(ref)
                    except _DIED:
                        counters.restarts["learner"] += 1
                        continue
                    except ray.exceptions.RayTaskError as err:
                        if isinstance(err.cause, _DIED):  # the replay died under its sample
                            counters.restarts["replay"] += 1
                            continue
                        raise
                    counters.gradient_steps = max(counters.gradient_steps, out["gradient_steps"])
                    timeline.setdefault("first_gradient_step", time.perf_counter() - t0)
                    last_progress = time.time()
            if run.num_timesteps > counted:
                if callback is not None:  # callbacks (e.g. evaluations) see the newest weights
                    version_seen = _refresh(store, learner_model, version_seen)
                counted, go_on = step_callbacks(
                    cb, learner_model, counted, run.num_timesteps, finished
                )
                finished = []
                if not go_on:
                    break
            now = time.time()
            if now - last_progress > max(3 * run.timeout, 60.0):
                raise RuntimeError(
                    f"the distributed run made no progress for {now - last_progress:.0f} s "
                    f"(env steps {run.num_timesteps}, gradient steps {counters.gradient_steps}); "
                    "see the Ray logs"
                )
            if now - last_log >= log_interval:
                _log(run, learner_model, replay, learner, store, counters, start)
                _write_record(run_dir, {**record, "num_timesteps": run.num_timesteps})
                last_log = now
        # the last steps: let the queued gradient steps finish, keep their result
        for ref in list(fits):
            try:
                out = ray.get(ref)
                counters.gradient_steps = max(counters.gradient_steps, out["gradient_steps"])
            except (*_DIED, ray.exceptions.RayTaskError):
                pass
        ray.get(learner.checkpoint.remote())
        final = ray.get(learner.state.remote())
        run._check.restore(final["learner"])
        stats = ray.get(replay.stats.remote())
        run.num_timesteps = max(run.num_timesteps, int(stats["inserted"]))
        run.stats = {**stats, **{f"restarts_{k}": v for k, v in counters.restarts.items()}}
        run.stats.update(
            gradient_steps=run._check.gradient_steps,
            weights_version=ray.get(store.version.remote()),
            restored_at=final["restored_at"],
            env_errors=counters.env_errors,
            relabelled=counters.relabelled,
            incarnations=ray.get(store.restarts.remote()),
            run_dir=str(run_dir),
            timeline=timeline,
        )
        _log(run, learner_model, replay, learner, store, counters, start)
        _write_record(run_dir, {**record, "num_timesteps": run.num_timesteps})
        ray.get(replay.close.remote())
    finally:
        cb.on_training_end()
        run.actors = {}
        actors.kill()
        if started:
            ray.shutdown()
    run.model = run._result(run._check)
    run.model.num_timesteps = run.num_timesteps
    return run.model


def _refresh(store: Any, model: Q2Opt, seen: int) -> int:
    """Give the driver's model the newest weights (for callbacks that evaluate it)."""
    weights = Weights.from_dict(ray.get(store.get.remote(seen)))
    if weights is None:
        return seen
    weights.load_into(model.policy)
    return weights.version


def _log(run, model, replay, learner, store, counters: _Counters, start: float) -> None:
    elapsed = max(time.time() - start, 1e-9)
    stats = ray.get(replay.stats.remote())
    train = ray.get(learner.stats.remote())
    version = ray.get(store.version.remote())
    log = model.logger
    log.record("time/total_timesteps", run.num_timesteps)
    log.record("time/elapsed_s", elapsed)
    log.record("distributed/env_steps_per_s", run.num_timesteps / elapsed)
    log.record("distributed/gradient_steps", train["gradient_steps"])
    log.record("distributed/gradient_steps_per_s", train["gradient_steps"] / elapsed)
    log.record("distributed/samples_per_insert", stats["sampled"] / max(stats["inserted"], 1))
    log.record("distributed/replay_size", stats["size"])
    log.record("distributed/weights_version", version)
    if counters.collector_versions:
        lag = version - min(counters.collector_versions.values())
        log.record("distributed/collector_weights_lag", lag)
    if counters.updater_versions:
        log.record(
            "distributed/updater_weights_lag", version - float(np.mean(counters.updater_versions))
        )
    for key, value in counters.restarts.items():
        log.record(f"distributed/restarts_{key}", value)
    if counters.successes:
        log.record("rollout/success_rate", float(np.mean(counters.successes)))
    for key, value in train.items():
        if key not in ("gradient_steps", "time"):
            log.record(f"train/{key}", value)
    log.dump(run.num_timesteps)


def learn_offline_with_ray(
    run: DistributedQ2Opt,
    dataset_id: str,
    gradient_steps: int,
    data_path: str | None = None,
    callback: Any = None,
    log_interval: float = 30.0,
) -> Q2Opt:
    """Batch RL on Ray: a replay holding the dataset, M updaters labelling its batches, the
    learner; no collectors. Callbacks are called once per gradient step (as ``learn_offline``).
    """
    m = run.bellman_updaters
    started = init_ray(run.address, max(os.cpu_count() or 1, m + 2), 2 * 1024**3)
    learner_model = run._check.model
    spec, settings, seed = run.spec, run.settings, run.seed
    dataset = {
        "dataset_id": dataset_id,
        "env_observation_space": spec.observation_space,
        "action_space": spec.action_space,
        "algorithm_observation_space": learner_model.observation_space,
        "data_path": data_path,
    }
    fresh = run.run_dir is None or not checkpoint_path(run.run_dir).is_file()
    actors = _Actors(
        run,
        0,
        (run.buffer_size, None, None, run.timeout, 1, dataset),
        run.run_dir,
        0,
        initial=run.initial_weights if fresh else None,
    )
    store, replay, learner, updaters = actors.store, actors.replay, actors.learner, actors.updaters
    run.actors = actors.handles()
    try:
        _started(actors.named(), run.timeout * 4)
        if not learner_model._custom_logger:
            learner_model.set_logger(
                configure_logger(settings.get("verbose", 0), None, "Ray", True)
            )
        cb = as_callback(callback, learner_model)
        cb.on_training_start(locals(), globals())
        counters = _Counters()
        labels: dict[Any, tuple[Any, Any, int]] = {}
        ready: deque[Any] = deque()
        fits: deque[Any] = deque()
        sample_seed, next_updater, done_steps = (0 if seed is None else int(seed)), 0, 0
        start = last_log = time.time()
        stop = False
        while done_steps < gradient_steps and not stop:
            while len(labels) + len(ready) + len(fits) < run.max_batches_in_flight:
                if ready and len(fits) < 2:
                    fits.append(learner.fit.remote(ready.popleft(), 0))
                elif len(labels) < 2 * m:
                    sample_seed += 1
                    j = next_updater % m
                    next_updater += 1
                    batch_ref = replay.sample.remote(run.batch_size, sample_seed)
                    status, labelled = updaters[j].label.options(num_returns=2).remote(batch_ref)
                    labels[status] = (batch_ref, labelled, 0)
                else:
                    break
            finished, _ = ray.wait([*labels, *fits], num_returns=1, timeout=1.0)
            for ref in finished:
                if ref in labels:
                    batch_ref, labelled, tries = labels.pop(ref)
                    try:
                        if ray.get(ref) is not None:
                            ready.append(labelled)
                    except (*_DIED, ray.exceptions.RayTaskError):
                        counters.restarts["updater"] += 1
                        if tries == 0:
                            j = next_updater % m
                            next_updater += 1
                            status, again = (
                                updaters[j].label.options(num_returns=2).remote(batch_ref)
                            )
                            labels[status] = (batch_ref, again, 1)
                else:
                    fits.remove(ref)
                    try:
                        out = ray.get(ref)
                    except (*_DIED, ray.exceptions.RayTaskError):
                        counters.restarts["learner"] += 1
                        continue
                    now_steps = int(out["gradient_steps"])
                    while done_steps < now_steps and not stop:
                        done_steps += 1
                        stop = not cb.on_step()
            if time.time() - last_log >= log_interval:
                log = learner_model.logger
                elapsed = time.time() - start
                log.record("distributed/gradient_steps", done_steps)
                log.record("distributed/gradient_steps_per_s", done_steps / max(elapsed, 1e-9))
                log.dump(done_steps)
                last_log = time.time()
        for ref in list(fits):
            try:
                ray.get(ref)
            except (*_DIED, ray.exceptions.RayTaskError):
                pass
        final = ray.get(learner.state.remote())
        run._check.restore(final["learner"])
        run.stats = {
            **ray.get(replay.stats.remote()),
            "gradient_steps": run._check.gradient_steps,
            **{f"restarts_{key}": v for key, v in counters.restarts.items()},
        }
        cb.on_training_end()
    finally:
        run.actors = {}
        actors.kill()
        if started:
            ray.shutdown()
    run.model = run._result(run._check)
    return run.model
