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
from collections.abc import Callable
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
from sb3_q2opt.distributed.progress import RunProgress
from sb3_q2opt.distributed.roles import Weights
from sb3_q2opt.distributed.wire import small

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


class _Startup:
    """The actors' starts, watched without waiting for them: when each was ready, and a
    constructor that raised (an env that cannot be built in a worker, a bad setting) or a start
    longer than ``timeout`` is one clear error, not a stall later.

    :param actors: the actors by a name for messages
    :param clock: a ``time.perf_counter()`` reading the ready times count from
    """

    def __init__(self, actors: dict[str, Any], timeout: float, clock: float) -> None:
        self.pending = {actor.__ray_ready__.remote(): name for name, actor in actors.items()}
        self.ready: dict[str, float] = {}
        self.clock, self.timeout = clock, float(timeout)
        self.deadline = time.perf_counter() + self.timeout

    def refs(self) -> list[Any]:
        return list(self.pending)

    def handle(self, ref: Any) -> bool:
        """Take ``ref`` if it is an actor's start (then True)."""
        name = self.pending.pop(ref, None)
        if name is None:
            return False
        try:
            ray.get(ref)
        except ray.exceptions.RayActorError as err:
            raise RuntimeError(f"{name} failed to start: {_first_line(err)}") from None
        self.ready[name] = time.perf_counter() - self.clock
        return True

    def check(self) -> None:
        if self.pending and time.perf_counter() > self.deadline:
            late = ", ".join(self.pending.values())
            raise RuntimeError(f"{late} did not start within {self.timeout:.0f} s")

    def wait(self) -> dict[str, float]:
        """Until every actor has started; the seconds each took (from ``clock``)."""
        while self.pending:
            left = max(self.deadline - time.perf_counter(), 0.0)
            done, _ = ray.wait(self.refs(), num_returns=1, timeout=left)
            for ref in done:
                self.handle(ref)
            if not done:
                self.check()
        return self.ready


class _Actors:
    """The run's actors, created all at once (none waits for another to start: on a small
    machine their starts, each a Python process importing torch, are most of the time to the
    first gradient step). Every role but the store restarts when it dies; roles find the store
    and the replay by name. Constructor arguments stay small at any image size (no argument
    in the object store, whose loss would break a restart: ray-project/ray#53727).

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
        # (its database's spaces pickle small, as the spec's: see sb3_q2opt.distributed.wire)
        self.replay = ReplayActor.options(num_cpus=0, name=names["replay"], **restart).remote(
            *small(replay_args)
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


def _dataset_spaces(run: DistributedQ2Opt) -> dict[str, Any]:
    """The spaces a dataset of the run's env is in: the env's layout and the algorithm's."""
    return {
        "env_observation_space": run.spec.observation_space,
        "action_space": run.spec.action_space,
        "algorithm_observation_space": run._check.model.observation_space,
    }


def _write_record(run_dir: Path, record: dict[str, Any]) -> None:
    tmp = run_dir / f".{RUN_FILE}.tmp"
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    os.replace(tmp, run_dir / RUN_FILE)


def _recycle(run: Any, counters: _Counters, collectors: list[Any], i: int, out: dict) -> None:
    """``restart_collectors_every``: once collector ``i``'s process has acted that many episodes
    and the replay acknowledged them all, kill it for Ray to restart (a new process and
    incarnation; nothing unacknowledged is lost). Its next call waits for the new process."""
    every = run.restart_collectors_every
    counters.recycling.discard(i)  # it answered: a planned restart of it is over
    if every and out["episodes_acted"] >= every and out["inserted"] is not None:
        ray.kill(collectors[i], no_restart=False)
        counters.recycling.add(i)
        counters.collector_recycles += 1


class _Counters:
    def __init__(self) -> None:
        self.restarts = {"collector": 0, "updater": 0, "learner": 0, "replay": 0}
        self.collector_recycles = 0  # planned restarts (restart_collectors_every): not faults
        self.recycling: set[int] = set()
        self.env_errors = 0
        self.relabelled = 0
        self.gradient_steps = 0
        self.successes: deque[bool] = deque(maxlen=100)
        self.collector_versions: dict[int, int] = {}
        self.updater_versions: deque[int] = deque(maxlen=50)


class _Pipeline:
    """Batches from the replay, labelled by the updaters, fitted by the learner: the part of the
    driver's loop that online and offline runs share. The driver only passes references.

    What is in flight is capped: ``max_in_flight`` batches sampled, labelled or queued for the
    learner, ``2·M`` labels, two queued gradient steps. A batch whose updater died (or whose
    sample the replay lost) is labelled again by the next updater, once; a gradient step lost
    with the learner is not sent again (a restarted learner continues from its checkpoint).

    :param seed: the first batch's sampling seed is the next one
    :param num_timesteps: the run's env steps now (what the learner records with its steps)
    """

    def __init__(
        self,
        run: DistributedQ2Opt,
        actors: _Actors,
        seed: int,
        counters: _Counters,
        num_timesteps: Callable[[], int] = lambda: 0,
    ) -> None:
        self.replay, self.updaters, self.learner = actors.replay, actors.updaters, actors.learner
        self.batch_size, self.max_in_flight = run.batch_size, run.max_batches_in_flight
        self.seed, self.counters, self.num_timesteps = seed, counters, num_timesteps
        self.labels: dict[Any, tuple[Any, Any, int]] = {}  # status -> (batch, labelled, tries)
        self.ready: deque[Any] = deque()  # labelled batches waiting for the learner
        self.fits: deque[Any] = deque()
        self.next_updater = 0

    def in_flight(self) -> int:
        return len(self.labels) + len(self.ready) + len(self.fits)

    def _label(self, batch_ref: Any, tries: int = 0) -> None:
        updater = self.updaters[self.next_updater % len(self.updaters)]
        self.next_updater += 1
        status, labelled = updater.label.options(num_returns=2).remote(batch_ref)
        self.labels[status] = (batch_ref, labelled, tries)

    def refill(self) -> None:
        """Send gradient steps and samples until the caps are reached."""
        while self.in_flight() < self.max_in_flight:
            if self.ready and len(self.fits) < 2:
                self.fits.append(
                    self.learner.fit.remote(self.ready.popleft(), self.num_timesteps())
                )
            elif len(self.labels) < 2 * len(self.updaters):
                self.seed += 1
                self._label(self.replay.sample.remote(self.batch_size, self.seed))
            else:
                break

    def refs(self) -> list[Any]:
        return [*self.labels, *self.fits]

    def handle(self, ref: Any) -> dict[str, Any] | None:
        """Take a finished label or gradient step; the learner's answer for a gradient step
        that was taken, else None."""
        if ref in self.labels:
            batch_ref, labelled, tries = self.labels.pop(ref)
            try:
                status = ray.get(ref)
            except (*_DIED, ray.exceptions.RayTaskError):
                self.counters.restarts["updater"] += 1
                if tries == 0:
                    self.counters.relabelled += 1
                    self._label(batch_ref, tries + 1)
                return None
            if status is not None:  # None: the sample timed out, or the replay restarted
                self.counters.updater_versions.append(status)
                self.ready.append(labelled)
            return None
        self.fits.remove(ref)
        try:
            out = ray.get(ref)
        except _DIED:
            self.counters.restarts["learner"] += 1
            return None
        except ray.exceptions.RayTaskError as err:
            if isinstance(err.cause, _DIED):  # the replay died under the batch's sample
                self.counters.restarts["replay"] += 1
                return None
            raise
        self.counters.gradient_steps = max(self.counters.gradient_steps, out["gradient_steps"])
        return out

    def drain(self) -> None:
        """Let the queued gradient steps finish (their count is kept)."""
        for ref in list(self.fits):
            try:
                out = ray.get(ref)
                self.counters.gradient_steps = max(
                    self.counters.gradient_steps, out["gradient_steps"]
                )
            except (*_DIED, ray.exceptions.RayTaskError):
                pass
        self.fits.clear()


def learn_with_ray(
    run: DistributedQ2Opt,
    total: int,
    callback: Any,
    log_interval: float,
    progress_bar: bool = False,
    progress_lines: Callable[[str], None] | None = None,
) -> Q2Opt:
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
        **_dataset_spaces(run),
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
    store, replay, learner, collectors = (
        actors.store,
        actors.replay,
        actors.learner,
        actors.collectors,
    )
    # the live handles, for callbacks that watch or fault-inject (tests); cleared at the end
    run.actors = actors.handles()
    named = actors.named()
    collect: dict[Any, int] = {}

    def submit_collect(i: int) -> None:
        collect[collectors[i].collect.remote(run.num_timesteps)] = i

    startup = _Startup(named, run.timeout * 4, t0)
    try:
        if saved is None:  # a new run: nothing inserted yet, the collectors act at once
            stats = {"inserted": 0, "episodes": 0}
        else:  # a resumed run's counts come from the replay (rebuilt from its database)
            _Startup({n: named[n] for n in ("the replay",)}, run.timeout * 4, t0).wait()
            stats = ray.get(replay.stats.remote())
        run.num_timesteps = int(stats["inserted"])
        run.episodes = int(stats["episodes"])
        for i in range(k):  # they act while the other actors are still starting
            submit_collect(i)
    except BaseException:
        _stop(run, actors, started)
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
    sample_seed = 0 if seed is None else int(seed) * 1_000_003
    pipe = _Pipeline(run, actors, sample_seed, counters, lambda: run.num_timesteps)
    progress = None
    start = last_log = last_progress = time.time()
    version_seen = -1
    counted = run.num_timesteps  # env steps the callbacks have seen
    finished: list[bool | None] = []  # episodes since the callbacks last ran

    def snapshot() -> dict[str, Any]:
        return _snapshot(run, replay, store, counters, start, counters.gradient_steps)

    try:
        progress = RunProgress(
            total, "env steps", bar=progress_bar, write=progress_lines, every_s=log_interval
        )
        while run.num_timesteps < total:
            pipe.refill()
            done, _ = ray.wait(
                [*startup.refs(), *collect, *pipe.refs()],
                num_returns=1,
                timeout=1.0,
                fetch_local=True,
            )
            for ref in done:
                if startup.handle(ref):
                    continue
                if ref in collect:
                    i = collect.pop(ref)
                    try:
                        out = ray.get(ref)
                    except _DIED:
                        if i in counters.recycling:  # the planned restart, not a fault:
                            time.sleep(0.05)  # calls fail until the new process is up
                        else:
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
                        _recycle(run, counters, collectors, i, out)
                    if run.num_timesteps < total:
                        submit_collect(i)
                elif pipe.handle(ref) is not None:
                    timeline.setdefault("first_gradient_step", time.perf_counter() - t0)
                    last_progress = time.time()
            startup.check()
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
            # numbers once every actor has started (until then a round trip would wait for it)
            up = not startup.pending
            if now - last_log >= log_interval and up:
                _log(learner_model, run.num_timesteps, snapshot(), learner)
                _write_record(run_dir, {**record, "num_timesteps": run.num_timesteps})
                last_log = now
            progress.advance(run.num_timesteps)
            if progress.due() and up:
                progress.update(run.num_timesteps, snapshot())
        timeline["actors_ready"] = startup.wait()  # (a short run may end before every start)
        pipe.drain()  # the last steps: let the queued gradient steps finish, keep their result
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
            collector_recycles=counters.collector_recycles,
            incarnations=ray.get(store.restarts.remote()),
            run_dir=str(run_dir),
            timeline=timeline,
        )
        last = _snapshot(run, replay, store, counters, start, run._check.gradient_steps)
        _log(learner_model, run.num_timesteps, last, learner)
        progress.close(last, run.num_timesteps)
        _write_record(run_dir, {**record, "num_timesteps": run.num_timesteps})
        ray.get(replay.close.remote())
    finally:
        cb.on_training_end()
        _stop(run, actors, started, progress)
    run.model = run._result(run._check)
    run.model.num_timesteps = run.num_timesteps
    return run.model


def _stop(
    run: DistributedQ2Opt, actors: _Actors, started: bool, progress: RunProgress | None = None
) -> None:
    """A run's end, however it ends: its bar closed, its actors gone, a Ray started here
    shut down."""
    if progress is not None:
        progress.close()
    run.actors = {}
    actors.kill()
    if started:
        ray.shutdown()


def _refresh(store: Any, model: Q2Opt, seen: int) -> int:
    """Give the driver's model the newest weights (for callbacks that evaluate it)."""
    weights = Weights.from_dict(ray.get(store.get.remote(seen)))
    if weights is None:
        return seen
    weights.load_into(model.policy)
    return weights.version


def _snapshot(
    run: DistributedQ2Opt,
    replay: Any,
    store: Any,
    counters: _Counters,
    start: float,
    gradient_steps: int,
) -> dict[str, Any]:
    """The run's numbers now, as the SB3 logger (``distributed/...``) and the progress bar and
    lines show them (two small round trips: the replay's counts, the store's version)."""
    elapsed = max(time.time() - start, 1e-9)
    stats = ray.get(replay.stats.remote())
    version = ray.get(store.version.remote())
    out: dict[str, Any] = {
        "env_steps_per_s": run.num_timesteps / elapsed,
        "gradient_steps": gradient_steps,
        "gradient_steps_per_s": gradient_steps / elapsed,
        "samples_per_insert": stats["sampled"] / max(stats["inserted"], 1),
        "replay_size": stats["size"],
        "weights_version": version,
        "restarts": sum(counters.restarts.values()),
        **{f"restarts_{key}": value for key, value in counters.restarts.items()},
        "episodes": run.episodes,
        "elapsed_s": elapsed,
    }
    if counters.collector_versions:
        out["collector_weights_lag"] = version - min(counters.collector_versions.values())
    if counters.updater_versions:
        out["updater_weights_lag"] = version - float(np.mean(counters.updater_versions))
    if counters.successes:
        out["success_rate"] = float(np.mean(counters.successes))
    return out


def _log(model: Q2Opt, step: int, values: dict[str, Any], learner: Any) -> None:
    """``values`` (a :func:`_snapshot`) and the learner's mean losses into the SB3 logger."""
    log = model.logger
    log.record("time/total_timesteps", step)
    log.record("time/elapsed_s", values["elapsed_s"])
    for key, value in values.items():
        if key == "success_rate":
            log.record("rollout/success_rate", value)
        elif key not in ("elapsed_s", "restarts", "episodes"):
            log.record(f"distributed/{key}", value)
    train = ray.get(learner.stats.remote())
    for key, value in train.items():
        if key not in ("gradient_steps", "time"):
            log.record(f"train/{key}", value)
    log.dump(step)


def learn_offline_with_ray(
    run: DistributedQ2Opt,
    dataset_id: str,
    gradient_steps: int,
    data_path: str | None = None,
    callback: Any = None,
    log_interval: float = 30.0,
    progress_bar: bool = False,
    progress_lines: Callable[[str], None] | None = None,
) -> Q2Opt:
    """Batch RL on Ray: a replay holding the dataset, M updaters labelling its batches, the
    learner; no collectors. Callbacks are called once per gradient step (as ``learn_offline``).
    """
    m = run.bellman_updaters
    started = init_ray(run.address, max(os.cpu_count() or 1, m + 2), 2 * 1024**3)
    learner_model = run._check.model
    settings, seed = run.settings, run.seed
    dataset = {"dataset_id": dataset_id, **_dataset_spaces(run), "data_path": data_path}
    fresh = run.run_dir is None or not checkpoint_path(run.run_dir).is_file()
    actors = _Actors(
        run,
        0,
        (run.buffer_size, None, None, run.timeout, 1, dataset),
        run.run_dir,
        0,
        initial=run.initial_weights if fresh else None,
    )
    store, replay, learner = actors.store, actors.replay, actors.learner
    run.actors = actors.handles()
    progress = None
    try:
        _Startup(actors.named(), run.timeout * 4, time.perf_counter()).wait()
        if not learner_model._custom_logger:
            learner_model.set_logger(
                configure_logger(settings.get("verbose", 0), None, "Ray", True)
            )
        cb = as_callback(callback, learner_model)
        cb.on_training_start(locals(), globals())
        counters = _Counters()
        pipe = _Pipeline(run, actors, 0 if seed is None else int(seed), counters)
        done_steps = 0
        start = last_log = time.time()
        progress = RunProgress(
            gradient_steps,
            "gradient steps",
            bar=progress_bar,
            write=progress_lines,
            every_s=log_interval,
        )

        def snapshot() -> dict[str, Any]:
            elapsed = max(time.time() - start, 1e-9)
            version = ray.get(store.version.remote())
            out = {
                "gradient_steps": done_steps,
                "gradient_steps_per_s": done_steps / elapsed,
                "restarts": sum(counters.restarts.values()),
            }
            if counters.updater_versions:
                out["updater_weights_lag"] = version - float(np.mean(counters.updater_versions))
            return out

        stop = False
        while done_steps < gradient_steps and not stop:
            pipe.refill()
            finished, _ = ray.wait(pipe.refs(), num_returns=1, timeout=1.0)
            for ref in finished:
                out = pipe.handle(ref)
                if out is None:
                    continue
                now_steps = int(out["gradient_steps"])
                while done_steps < now_steps and not stop:
                    done_steps += 1
                    stop = not cb.on_step()
            if time.time() - last_log >= log_interval:
                log = learner_model.logger
                values = snapshot()
                log.record("distributed/gradient_steps", done_steps)
                log.record("distributed/gradient_steps_per_s", values["gradient_steps_per_s"])
                log.dump(done_steps)
                last_log = time.time()
            progress.advance(done_steps)
            if progress.due():
                progress.update(done_steps, snapshot())
        pipe.drain()
        final = ray.get(learner.state.remote())
        run._check.restore(final["learner"])
        run.stats = {
            **ray.get(replay.stats.remote()),
            "gradient_steps": run._check.gradient_steps,
            **{f"restarts_{key}": v for key, v in counters.restarts.items()},
        }
        progress.close(snapshot(), done_steps)
        cb.on_training_end()
    finally:
        _stop(run, actors, started, progress)
    run.model = run._result(run._check)
    return run.model
