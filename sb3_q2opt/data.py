"""Episode datasets (Minari) for batch RL: recording, replay-buffer export, validation, streaming.

The paper trains its real-robot models offline from a database of stored episodes and runs batch-RL
experiments in simulation (section "Batch RL and Exploitation"). This module stores such episodes as
`Minari <https://minari.farama.org>`_ datasets and feeds them back to :class:`~sb3_q2opt.Q2Opt`:

* :func:`collect` records episodes of an env with a scripted, random or trained policy (optionally
  epsilon-greedy), in ``workers`` parallel processes;
* :func:`export_replay_buffer` turns an online run's SB3 replay buffer into a dataset (the paper's
  "all transitions collected during training");
* :func:`load` / :func:`validate` open a dataset and check it, raising :class:`DatasetError`;
* :class:`DatasetReplay` is a disk-streaming, buffer-like sampler with SB3's ``sample`` signature;
* :func:`learn_offline` trains a model from a dataset without any env step.

On-disk layout (readable by :func:`minari.load_dataset`)::

    <MINARI_DATASETS_PATH>/<dataset_id>/data/
        metadata.json           Minari's dataset metadata (+ a "q2opt" section), replaced atomically
        main_data.hdf5          one HDF5 *external link* per episode: /episode_<i> -> episodes/...
        episodes/episode_0000000.hdf5   one finished episode each, Minari's episode-group layout

Every episode is written to its own file first, then made visible by atomically replacing
``main_data.hdf5`` (a small file of links) and ``metadata.json``. A collection stopped at any
instant, even by ``SIGKILL``, therefore leaves a dataset that loads and holds every episode that
had finished. Frames are stored raw (uint8, no JPEG), one HDF5 chunk per frame, so that a single
transition can be read without reading its episode.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import time
import traceback
import uuid
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np
import torch as th
from gymnasium import spaces

__all__ = [
    "DatasetError",
    "CollectionInterrupted",
    "INFO_KEYS",
    "collect",
    "export_replay_buffer",
    "load",
    "validate",
    "dataset_env_kwargs",
    "DatasetReplay",
    "learn_offline",
]

#: Per-step infos kept by :func:`collect` (BinGrasp-v0's; other keys can be asked for).
INFO_KEYS: tuple[str, ...] = ("is_success", "max_contact_force", "high_force_contacts")
# Values recorded where an info lacks a key (e.g. the reset info, or is_success before the end).
_INFO_DEFAULTS: dict[str, Any] = {
    "is_success": False,
    "max_contact_force": 0.0,
    "high_force_contacts": 0,
}
FORMAT_VERSION = 1
_MAIN_FILE = "main_data.hdf5"
_METADATA_FILE = "metadata.json"
_EPISODE_DIR = "episodes"
_EPISODE_GROUP = "episode"  # group name inside each episode file


class DatasetError(ValueError):
    """A dataset is missing, malformed, corrupt or does not fit the env / model.

    The message always names the dataset.
    """


class CollectionInterrupted(KeyboardInterrupt):
    """Raised by :func:`collect` on Ctrl-C after the finished episodes were kept on disk.

    :param message: what happened
    :param dataset_id: the dataset's id
    :param episodes: number of finished episodes kept
    """

    def __init__(self, message: str, dataset_id: str, episodes: int):
        super().__init__(message)
        self.dataset_id = dataset_id
        self.episodes = episodes


# --------------------------------------------------------------------------------------------- #
# paths, ids, metadata
# --------------------------------------------------------------------------------------------- #


def _datasets_root(data_path: str | os.PathLike | None) -> Path:
    """The local datasets' root: ``data_path``, else Minari's (``MINARI_DATASETS_PATH``)."""
    if data_path is not None:
        return Path(data_path)
    env_root = os.environ.get("MINARI_DATASETS_PATH")
    if env_root:
        return Path(env_root)
    return Path.home() / ".minari" / "datasets"


def _check_dataset_id(dataset_id: Any) -> tuple[str | None, str, int]:
    from minari.dataset.minari_dataset import DATASET_ID_RE

    if not isinstance(dataset_id, str):
        raise DatasetError(f"dataset id must be a string, got {dataset_id!r}")
    match = DATASET_ID_RE.fullmatch(dataset_id)
    if match is None or match.group("version") is None:
        raise DatasetError(
            f"malformed dataset id {dataset_id!r}: expected '(namespace/)name-v<version>', "
            "e.g. 'bingrasp/scripted-v0'"
        )
    return match.group("namespace"), match.group("dataset"), int(match.group("version"))


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, default=_json_default)
    os.replace(tmp, path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (set, tuple)):
        return list(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return repr(obj)


def _jsonable(obj: Any) -> Any:
    """A JSON round trip of ``obj`` (tuples become lists, numpy scalars plain numbers)."""
    return json.loads(json.dumps(obj, default=_json_default))


def _make_namespaces(root: Path, namespace: str | None) -> None:
    # Minari lists namespaces by their namespace_metadata.json; create missing ones (no overwrite).
    if namespace is None:
        return
    parts = namespace.split("/")
    for i in range(1, len(parts) + 1):
        folder = root.joinpath(*parts[:i])
        folder.mkdir(parents=True, exist_ok=True)
        meta = folder / "namespace_metadata.json"
        if not meta.exists():
            _write_json_atomic(meta, {})


# --------------------------------------------------------------------------------------------- #
# episodes in memory and on disk
# --------------------------------------------------------------------------------------------- #


@dataclass
class _Episode:
    """One finished episode: T steps, T + 1 observations (the reset one first), Minari-style."""

    observations: np.ndarray | dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rewards)


def _frame_chunks(shape: tuple[int, ...]) -> tuple[int, ...] | bool:
    # One chunk per frame for images (random access to one transition); auto otherwise.
    if len(shape) >= 3 or (len(shape) >= 2 and int(np.prod(shape[1:])) >= 1024):
        return (1, *shape[1:])
    return True


def _write_obs(group: h5py.Group, name: str, obs: np.ndarray | dict[str, np.ndarray]) -> None:
    if isinstance(obs, dict):
        sub = group.create_group(name)
        for key, value in obs.items():
            _write_obs(sub, key, value)
        return
    obs = np.ascontiguousarray(obs)
    group.create_dataset(name, data=obs, chunks=_frame_chunks(obs.shape))


def _write_episode_file(path: Path, episode: _Episode) -> None:
    """Write ``episode`` to a new HDF5 file at ``path`` (Minari's episode-group layout)."""
    with h5py.File(path, "w", track_order=True) as f:
        g = f.create_group(_EPISODE_GROUP)
        for key, value in episode.attrs.items():
            if value is not None:
                g.attrs[key] = value
        g.attrs["total_steps"] = len(episode)
        _write_obs(g, "observations", episode.observations)
        g.create_dataset("actions", data=np.asarray(episode.actions), chunks=True)
        g.create_dataset("rewards", data=np.asarray(episode.rewards), chunks=True)
        g.create_dataset("terminations", data=np.asarray(episode.terminations, dtype=bool))
        g.create_dataset("truncations", data=np.asarray(episode.truncations, dtype=bool))
        infos = g.create_group("infos")
        for key, value in episode.infos.items():
            infos.create_dataset(key, data=np.asarray(value))


class _DatasetWriter:
    """Creates a dataset and commits finished episodes to it, crash-safe after every episode.

    Commit order for episode ``i``: its own file (written under a temporary name, then renamed),
    then ``main_data.hdf5`` with one more link (a copy, then ``os.replace``), then ``metadata.json``
    (``os.replace``). The readers trust ``metadata.json``'s ``total_episodes``, so a process killed
    between two of these steps leaves the dataset as it was after episode ``i - 1``.
    """

    def __init__(
        self,
        dataset_id: str,
        *,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        env_spec: Any = None,
        data_path: str | os.PathLike | None = None,
        algorithm_name: str | None = None,
        description: str | None = None,
        q2opt_metadata: dict[str, Any] | None = None,
    ):
        from minari import __version__ as minari_version
        from minari.serialization import serialize_space

        namespace, _, _ = _check_dataset_id(dataset_id)
        self.dataset_id = dataset_id
        root = _datasets_root(data_path)
        self.dataset_dir = root / dataset_id
        if self.dataset_dir.exists():
            raise DatasetError(
                f"dataset {dataset_id!r} already exists at {self.dataset_dir}; "
                "choose another id or version, or delete it (minari.delete_dataset)"
            )
        try:
            obs_json = serialize_space(observation_space)
            act_json = serialize_space(action_space)
        except Exception as exc:  # noqa: BLE001 - any unsupported space
            raise DatasetError(
                f"dataset {dataset_id!r}: cannot store spaces {observation_space} / "
                f"{action_space} ({exc})"
            ) from exc
        _make_namespaces(root, namespace)
        self.data_dir = self.dataset_dir / "data"
        self.episode_dir = self.data_dir / _EPISODE_DIR
        self.episode_dir.mkdir(parents=True)
        self.main_path = self.data_dir / _MAIN_FILE
        self.meta_path = self.data_dir / _METADATA_FILE
        self.total_episodes = 0
        self.total_steps = 0
        self._bytes = 0
        self.metadata: dict[str, Any] = {
            "dataset_id": dataset_id,
            "total_episodes": 0,
            "total_steps": 0,
            "data_format": "hdf5",
            "jpeg_encoding": False,
            "observation_space": obs_json,
            "action_space": act_json,
            "minari_version": minari_version,
            "author": ["q2opt"],
            "dataset_size": 0.0,
        }
        if env_spec is not None:
            try:
                self.metadata["env_spec"] = env_spec.to_json()
            except Exception as exc:  # noqa: BLE001 - kwargs that JSON cannot hold
                warnings.warn(
                    f"dataset {dataset_id!r}: env spec not stored ({exc}); "
                    "recover_environment() will not work",
                    stacklevel=3,
                )
        if algorithm_name is not None:
            self.metadata["algorithm_name"] = algorithm_name
        if description is not None:
            self.metadata["description"] = description
        q2 = {"format_version": FORMAT_VERSION, "layout": "episode-files+external-links"}
        q2.update(q2opt_metadata or {})
        q2["status"] = "collecting"
        self.metadata["q2opt"] = _jsonable(q2)
        with h5py.File(self.main_path, "w"):
            pass
        self._write_metadata()

    def _write_metadata(self) -> None:
        self.metadata["total_episodes"] = self.total_episodes
        self.metadata["total_steps"] = self.total_steps
        self.metadata["dataset_size"] = round(self._bytes / 1e6, 1)
        _write_json_atomic(self.meta_path, self.metadata)

    def new_temp_path(self, tag: str = "") -> Path:
        """A temporary episode file name inside the dataset (never read by Minari)."""
        return self.episode_dir / f".tmp-{tag}{uuid.uuid4().hex}.hdf5"

    def commit(self, temp_file: Path, n_steps: int) -> int:
        """Make the episode in ``temp_file`` episode number ``total_episodes``; returns its id."""
        i = self.total_episodes
        with h5py.File(temp_file, "r+") as f:
            f[_EPISODE_GROUP].attrs["id"] = i
        name = f"episode_{i:07d}.hdf5"
        final = self.episode_dir / name
        os.replace(temp_file, final)
        self._bytes += final.stat().st_size
        # main_data.hdf5 with one more link, replaced atomically (it is small: ~60 bytes a link)
        tmp_main = self.data_dir / f".{_MAIN_FILE}.{uuid.uuid4().hex}.tmp"
        shutil.copyfile(self.main_path, tmp_main)
        with h5py.File(tmp_main, "r+") as f:
            f[f"episode_{i}"] = h5py.ExternalLink(f"{_EPISODE_DIR}/{name}", f"/{_EPISODE_GROUP}")
        os.replace(tmp_main, self.main_path)
        self.total_episodes = i + 1
        self.total_steps += int(n_steps)
        self._write_metadata()
        return i

    def write_episode(self, episode: _Episode) -> int:
        tmp = self.new_temp_path()
        _write_episode_file(tmp, episode)
        return self.commit(tmp, len(episode))

    def finish(self, status: str, **extra: Any) -> None:
        self.metadata["q2opt"]["status"] = status
        self.metadata["q2opt"].update(_jsonable(extra))
        self._write_metadata()
        for leftover in self.episode_dir.glob(".tmp-*"):
            leftover.unlink(missing_ok=True)

    def dataset(self):
        import minari

        return minari.MinariDataset(self.data_dir)


# --------------------------------------------------------------------------------------------- #
# collection
# --------------------------------------------------------------------------------------------- #


def _episode_seeds(seed: int, episodes: int) -> list[tuple[int, int]]:
    """(env reset seed, policy seed) of each scheduled episode: a function of (seed, index) only."""
    out = []
    for j in range(episodes):
        state = np.random.SeedSequence(seed, spawn_key=(j,)).generate_state(2, dtype=np.uint32)
        out.append((int(state[0]), int(state[1])))
    return out


@dataclass
class _PolicySpec:
    kind: str  # "scripted" | "oracle" | "random" | "model" | "object"
    path: str | None = None
    obj: Any = None
    deterministic: bool = True

    def describe(self) -> str:
        if self.kind == "model":
            return f"model:{self.path}"
        if self.kind == "object":
            return f"object:{type(self.obj).__module__}.{type(self.obj).__qualname__}"
        return self.kind


def _parse_policy(policy: Any, dataset_id: str, deterministic: bool) -> _PolicySpec:
    if isinstance(policy, (str, os.PathLike)):
        text = os.fspath(policy)
        if text in ("scripted", "oracle", "random"):
            return _PolicySpec(text)
        if text.endswith(".zip"):
            if not os.path.isfile(text):
                raise DatasetError(f"dataset {dataset_id!r}: policy model {text!r} does not exist")
            return _PolicySpec("model", path=os.path.abspath(text), deterministic=deterministic)
        raise DatasetError(
            f"dataset {dataset_id!r}: unknown policy {text!r}; expected 'scripted', 'oracle', "
            "'random', a path to a model .zip, or an object with SB3's predict()"
        )
    if callable(getattr(policy, "predict", None)):
        return _PolicySpec("object", obj=policy, deterministic=deterministic)
    raise DatasetError(
        f"dataset {dataset_id!r}: policy {policy!r} has no predict(); expected 'scripted', "
        "'random', a path to a model .zip, or an object with SB3's predict()"
    )


class _Actor:
    """Chooses actions for one env, episode by episode, from a :class:`_PolicySpec`."""

    def __init__(self, spec: _PolicySpec, env: gym.Env, epsilon: float):
        self.spec = spec
        self.env = env
        self.epsilon = epsilon
        self.model = None
        if spec.kind == "model":
            from sb3_q2opt import Q2Opt

            self.model = Q2Opt.load(spec.path, device="cpu")
        elif spec.kind == "object":
            self.model = spec.obj
        self._scripted = None
        self._state: Any = None
        self._first = True
        self.rng = np.random.default_rng(0)

    def start_episode(self, policy_seed: int) -> None:
        self.rng = np.random.default_rng(policy_seed)
        self.env.action_space.seed(int(self.rng.integers(2**31)))
        self._state = None
        self._first = True
        if self.spec.kind in ("scripted", "oracle"):
            import grasp_gym

            # A fresh plan generator per episode, seeded from the episode's own seed. The oracle
            # (privileged, near-optimal) reads the true object poses of this very env.
            cls = (
                grasp_gym.ScriptedGraspPolicy
                if self.spec.kind == "scripted"
                else grasp_gym.OracleGraspPolicy
            )
            self._scripted = cls(self.env, seed=policy_seed)

    def act(self, obs: Any) -> np.ndarray:
        if self.spec.kind == "random":
            action = self.env.action_space.sample()
        else:
            model = self._scripted if self.spec.kind in ("scripted", "oracle") else self.model
            action, self._state = model.predict(
                obs,
                state=self._state,
                episode_start=np.array([self._first]),
                deterministic=self.spec.deterministic,
            )
        self._first = False
        # epsilon-greedy: a uniformly random action with probability epsilon (the paper's 0.2)
        if self.epsilon > 0.0 and self.rng.random() < self.epsilon:
            action = self.env.action_space.sample()
        return np.asarray(action, dtype=getattr(self.env.action_space, "dtype", None))


def _stack_obs(frames: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(frames[0], Mapping):
        return {k: np.stack([np.asarray(f[k]) for f in frames]) for k in frames[0]}
    return np.stack([np.asarray(f) for f in frames])


def _info_arrays(infos: list[dict[str, Any]], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key in keys:
        present = [info[key] for info in infos if key in info]
        if not present:  # never reported by this env: not recorded
            continue
        default = _INFO_DEFAULTS.get(key)
        if default is None:
            default = np.zeros_like(np.asarray(present[0]))
        values = [np.asarray(info.get(key, default)) for info in infos]
        dtype = np.result_type(*[np.asarray(default)] + values)
        out[key] = np.stack(values).astype(dtype)
    return out


def _run_episode(
    env: gym.Env, actor: _Actor, reset_seed: int, policy_seed: int, info_keys: tuple[str, ...]
) -> _Episode:
    actor.start_episode(policy_seed)
    obs, info = env.reset(seed=reset_seed)
    frames, actions, rewards, terms, truncs, infos = [obs], [], [], [], [], [info]
    while True:
        action = actor.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        frames.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        infos.append(info)
        if terminated or truncated:
            break
    return _Episode(
        observations=_stack_obs(frames),
        actions=np.stack(actions),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        infos=_info_arrays(infos, info_keys),
        attrs={"seed": reset_seed, "policy_seed": policy_seed},
    )


def _make_env(env_id: str, env_kwargs: dict[str, Any]) -> gym.Env:
    if env_id.split(":")[-1].startswith("BinGrasp"):
        import grasp_gym  # noqa: F401  (registers BinGrasp-v0)
    return gym.make(env_id, **env_kwargs)


def _die_with_parent() -> None:
    # Linux: have the kernel SIGKILL this worker when the collecting process dies (even by SIGKILL).
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: fall back on the parent-pid check per episode
        pass


def _worker_main(
    worker: int,
    parent_pid: int,
    env_id: str,
    env_kwargs: dict[str, Any],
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
        env = _make_env(env_id, env_kwargs)
        actor = _Actor(policy, env, epsilon)
        while True:
            task = tasks.get()
            if task is None or os.getppid() != parent_pid:
                break
            index, reset_seed, policy_seed = task
            episode = _run_episode(env, actor, reset_seed, policy_seed, info_keys)
            episode.attrs.update(collection_index=index, worker=worker)
            path = Path(episode_dir) / f".tmp-w{worker}-{uuid.uuid4().hex}.hdf5"
            _write_episode_file(path, episode)
            results.put(("episode", worker, str(path), _summary(episode)))
    except BaseException:  # noqa: BLE001 - report every failure to the collecting process
        results.put(("error", worker, traceback.format_exc(), None))
    finally:
        if env is not None:
            env.close()
        results.put(("done", worker, None, None))


def _summary(episode: _Episode) -> dict[str, Any]:
    success = episode.infos.get("is_success")
    return {
        "steps": len(episode),
        "return": float(np.sum(episode.rewards)),
        "success": bool(success[-1]) if success is not None else None,
    }


def _resolved_env_metadata(env: gym.Env) -> dict[str, Any]:
    u = env.unwrapped
    out: dict[str, Any] = {}
    for attr in (
        "image_size",
        "renderer",
        "object_set",
        "object_split",
        "object_seed",
        "max_steps",
        "gamma",
        "obs_mode",
        "binary_action_dims",
    ):
        if hasattr(u, attr):
            out[attr] = getattr(u, attr)
    return _jsonable(out)


def collect(
    env_id: str,
    *,
    env_kwargs: dict[str, Any] | None = None,
    policy: Any = "scripted",
    epsilon: float = 0.0,
    episodes: int,
    dataset_id: str,
    workers: int = 1,
    seed: int = 0,
    progress_bar: bool = True,
    data_path: str | os.PathLike | None = None,
    info_keys: tuple[str, ...] = INFO_KEYS,
    deterministic: bool = True,
    description: str | None = None,
):
    """Record ``episodes`` episodes of ``env_id`` as the Minari dataset ``dataset_id``.

    Each episode ``j`` resets the env with a seed and drives the policy (and epsilon draws) with
    a second seed, both a function of ``(seed, j)`` only: the same call gives the same episodes
    with any number of workers (their order in the dataset may differ with ``workers > 1``; the
    episode attribute ``collection_index`` is ``j``).

    Every finished episode is on disk and the dataset loadable at any time; on Ctrl-C the
    collection stops, keeps what finished and raises :class:`CollectionInterrupted`.

    :param env_id: a registered Gymnasium id, e.g. ``"BinGrasp-v0"``
    :param env_kwargs: keyword arguments for ``gym.make`` (e.g. ``{"image_size": 64}``)
    :param policy: ``"scripted"`` (``grasp_gym.ScriptedGraspPolicy``, the paper's exploration
        policy), ``"random"`` (uniform actions), a path to a ``Q2Opt`` model ``.zip`` (loaded with
        ``Q2Opt.load``), or any object with SB3's ``predict`` (``workers > 1`` needs it picklable)
    :param epsilon: probability of replacing the policy's action by a uniformly random one
    :param episodes: number of episodes to record
    :param dataset_id: Minari id, ``(namespace/)name-v<version>``, e.g. ``"bingrasp/scripted-v0"``
    :param workers: number of env processes (1: collect in this process)
    :param seed: seed from which every episode's seeds are derived
    :param progress_bar: show a tqdm progress bar
    :param data_path: datasets root folder (default: ``MINARI_DATASETS_PATH``, else
        ``~/.minari/datasets``)
    :param info_keys: per-step info entries to keep (missing entries get a default value)
    :param deterministic: passed to model / object policies' ``predict``
    :param description: free text stored in the metadata
    :return: the dataset, as loaded by Minari
    :raises DatasetError: on bad arguments (naming the dataset), an existing dataset id, or a
        failing worker (the finished episodes are kept)
    """
    _check_dataset_id(dataset_id)
    if not isinstance(env_id, str):
        raise DatasetError(f"dataset {dataset_id!r}: env_id must be a string, got {env_id!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise DatasetError(
            f"dataset {dataset_id!r}: episodes must be an int >= 1, got {episodes!r}"
        )
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise DatasetError(f"dataset {dataset_id!r}: workers must be an int >= 1, got {workers!r}")
    if not (isinstance(epsilon, (int, float)) and 0.0 <= float(epsilon) <= 1.0):
        raise DatasetError(f"dataset {dataset_id!r}: epsilon must be in [0, 1], got {epsilon!r}")
    epsilon = float(epsilon)
    episodes, workers = int(episodes), int(workers)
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
        probe = _make_env(env_id, env_kwargs)
    except Exception as exc:  # noqa: BLE001 - unknown id, bad kwargs: one clear message
        raise DatasetError(f"dataset {dataset_id!r}: cannot make env {env_id!r}: {exc}") from exc
    try:
        if spec.kind == "scripted":
            try:
                import grasp_gym

                grasp_gym.ScriptedGraspPolicy(probe, seed=0)
            except ValueError as exc:
                raise DatasetError(f"dataset {dataset_id!r}: policy 'scripted': {exc}") from exc
        env_meta = _resolved_env_metadata(probe)
        writer = _DatasetWriter(
            dataset_id,
            observation_space=probe.observation_space,
            action_space=probe.action_space,
            env_spec=probe.spec,
            data_path=data_path,
            algorithm_name=spec.describe(),
            description=description,
            q2opt_metadata={
                "collector": "collect",
                "env_id": env_id,
                "env_kwargs": env_kwargs,
                "env": env_meta,
                "image_size": env_meta.get("image_size"),
                "renderer": env_meta.get("renderer"),
                "object_set": env_meta.get("object_set"),
                "object_split": env_meta.get("object_split"),
                "object_seed": env_meta.get("object_seed"),
                "policy": spec.describe(),
                "epsilon": epsilon,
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
        probe.close()
        raise
    if workers > 1:
        probe.close()
        probe = None
    schedule = _episode_seeds(seed, episodes)
    pbar = None
    if progress_bar:
        from tqdm.auto import tqdm

        pbar = tqdm(total=episodes, desc=f"collect {dataset_id}", unit="ep")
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

    started = time.perf_counter()
    try:
        if workers == 1:
            env = probe if probe is not None else _make_env(env_id, env_kwargs)
            try:
                actor = _Actor(spec, env, epsilon)
                for j, (reset_seed, policy_seed) in enumerate(schedule):
                    episode = _run_episode(env, actor, reset_seed, policy_seed, tuple(info_keys))
                    episode.attrs.update(collection_index=j, worker=0)
                    writer.write_episode(episode)
                    on_committed(_summary(episode))
            finally:
                env.close()
        else:
            _collect_parallel(
                writer,
                env_id,
                env_kwargs,
                spec,
                epsilon,
                tuple(info_keys),
                schedule,
                workers,
                on_committed,
            )
    except KeyboardInterrupt:
        writer.finish("interrupted", elapsed_s=time.perf_counter() - started)
        if pbar is not None:
            pbar.close()
        raise CollectionInterrupted(
            f"collection of dataset {dataset_id!r} interrupted: kept {writer.total_episodes} "
            f"finished episodes ({writer.total_steps} steps) in {writer.dataset_dir}",
            dataset_id,
            writer.total_episodes,
        ) from None
    except BaseException:
        writer.finish("failed", elapsed_s=time.perf_counter() - started)
        if pbar is not None:
            pbar.close()
        raise
    if pbar is not None:
        pbar.close()
    writer.finish("complete", elapsed_s=time.perf_counter() - started)
    return writer.dataset()


def _collect_parallel(
    writer: _DatasetWriter,
    env_id: str,
    env_kwargs: dict[str, Any],
    spec: _PolicySpec,
    epsilon: float,
    info_keys: tuple[str, ...],
    schedule: list[tuple[int, int]],
    workers: int,
    on_committed: Callable[[dict[str, Any]], None],
) -> None:
    import multiprocessing as mp
    import queue as queue_mod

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
                env_id,
                env_kwargs,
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
    try:
        while done < workers:
            try:
                kind, worker, payload, summary = results.get(timeout=1.0)
            except queue_mod.Empty:
                dead = [w for w, p in enumerate(procs) if not p.is_alive() and p.exitcode != 0]
                if dead and results.empty():
                    error = f"worker {dead[0]} died with exit code {procs[dead[0]].exitcode}"
                    break
                continue
            if kind == "episode":
                writer.commit(Path(payload), summary["steps"])
                on_committed(summary)
            elif kind == "error":
                error = f"worker {worker} failed:\n{payload}"
                break
            else:
                done += 1
    finally:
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
# replay-buffer export
# --------------------------------------------------------------------------------------------- #


def _native_spaces(env: Any) -> tuple[spaces.Space | None, spaces.Space | None, Any]:
    """Observation space, action space and EnvSpec of the single, unwrapped-by-SB3 env."""
    from stable_baselines3.common.vec_env import VecEnv

    if env is None:
        return None, None, None
    if isinstance(env, str):
        probe = gym.make(env)
        try:
            return probe.observation_space, probe.action_space, probe.spec
        finally:
            probe.close()
    if isinstance(env, VecEnv):
        obs_space = env.get_attr("observation_space", [0])[0]
        act_space = env.get_attr("action_space", [0])[0]
        spec = env.get_attr("spec", [0])[0]
        return obs_space, act_space, spec
    if isinstance(env, gym.Env):
        return env.observation_space, env.action_space, env.spec
    raise DatasetError(f"env must be an env id, a gymnasium Env or an SB3 VecEnv, got {env!r}")


def _layout_converter(
    stored: spaces.Space, target: spaces.Space, what: str
) -> Callable[[np.ndarray], np.ndarray]:
    """A function mapping arrays of ``stored``'s layout (leading batch dim) to ``target``'s."""
    if stored.shape == target.shape:
        return lambda x: x
    s, t = tuple(stored.shape or ()), tuple(target.shape or ())
    if len(s) == 3 and s == (t[2], t[0], t[1]):  # (C, H, W) -> (H, W, C)
        return lambda x: np.moveaxis(x, -3, -1)
    if len(s) == 3 and s == (t[1], t[2], t[0]):  # (H, W, C) -> (C, H, W)
        return lambda x: np.moveaxis(x, -1, -3)
    raise DatasetError(f"{what}: shape {s} does not match {t}")


def _unscale(actions: np.ndarray, space: spaces.Space) -> np.ndarray:
    # SB3 off-policy buffers store Box actions scaled to [-1, 1]; datasets hold env actions.
    if (
        isinstance(space, spaces.Box)
        and np.all(np.isfinite(space.low))
        and np.all(np.isfinite(space.high))
    ):
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        out = low + 0.5 * (actions.astype(np.float64) + 1.0) * (high - low)
        return out.astype(space.dtype)
    return actions


def export_replay_buffer(
    model_or_buffer: Any,
    dataset_id: str,
    env: Any = None,
    *,
    data_path: str | os.PathLike | None = None,
    description: str | None = None,
):
    """Store an SB3 replay buffer's transitions (e.g. an online run's) as a Minari dataset.

    The buffer's env columns are split into episodes at ``dones``; handles ``n_envs >= 1``,
    a wrapped-around buffer (the oldest episode of each column may start mid-episode: episode
    attribute ``starts_mid_episode``) and ``optimize_memory_usage=True`` (whose buffer cannot
    hold the terminal observation of a finished episode: its last frame repeats the previous one,
    attribute ``terminal_observation_missing``; ``done = 1`` there, so no Bellman target uses it).
    The still running episode of each column is stored truncated. Actions are unscaled from
    SB3's [-1, 1] to the env's action space; channel-first image observations (SB3's
    ``VecTransposeImage``) are stored in the env's own layout.

    :param model_or_buffer: an off-policy SB3 model (its ``replay_buffer`` is used), or a
        ``ReplayBuffer`` / ``DictReplayBuffer``
    :param dataset_id: the new dataset's id
    :param env: the env the transitions came from (id, Env or VecEnv): gives the dataset's spaces
        and env spec; default: the model's env, else the buffer's spaces
    :param data_path: datasets root folder (default: Minari's)
    :param description: free text stored in the metadata
    :return: the dataset
    """
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

    _check_dataset_id(dataset_id)
    model = None
    buffer = model_or_buffer
    if not isinstance(buffer, (ReplayBuffer, DictReplayBuffer)):
        model = model_or_buffer
        buffer = getattr(model, "replay_buffer", None)
        if not isinstance(buffer, (ReplayBuffer, DictReplayBuffer)):
            raise DatasetError(
                f"dataset {dataset_id!r}: expected an SB3 ReplayBuffer or a model holding one, "
                f"got {type(model_or_buffer).__name__}"
            )
        if env is None:
            env = model.get_env()
    if buffer.size() == 0:
        raise DatasetError(f"dataset {dataset_id!r}: the replay buffer is empty")
    obs_space, act_space, env_spec = _native_spaces(env)
    obs_space = obs_space or buffer.observation_space
    act_space = act_space or buffer.action_space
    is_dict = isinstance(buffer, DictReplayBuffer)
    if is_dict:
        convert = {
            k: _layout_converter(buffer.observation_space[k], obs_space[k], f"observation {k!r}")
            for k in buffer.observations
        }
    else:
        convert = _layout_converter(buffer.observation_space, obs_space, "observation")
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    size, n_envs = buffer.buffer_size, buffer.n_envs

    def take(arrays: Any, rows: np.ndarray, e: int) -> Any:
        if is_dict:
            return {k: convert[k](arrays[k][rows, e]) for k in arrays}
        return convert(arrays[rows, e])

    def cat(a: Any, b: Any) -> Any:
        if is_dict:
            return {k: np.concatenate([a[k], b[k]]) for k in a}
        return np.concatenate([a, b])

    if buffer.full:
        order = np.concatenate([np.arange(buffer.pos, size), np.arange(0, buffer.pos)])
        if optimize:
            order = order[1:]  # the oldest obs was overwritten by the newest next_obs
    else:
        order = np.arange(0, buffer.pos)
    writer = _DatasetWriter(
        dataset_id,
        observation_space=obs_space,
        action_space=act_space,
        env_spec=env_spec,
        data_path=data_path,
        algorithm_name=type(model).__name__ if model is not None else "replay_buffer",
        description=description,
        q2opt_metadata={
            "collector": "export_replay_buffer",
            "buffer_class": type(buffer).__name__,
            "buffer_size": size,
            "n_envs": n_envs,
            "full": bool(buffer.full),
            "optimize_memory_usage": optimize,
            "handle_timeout_termination": bool(buffer.handle_timeout_termination),
            "num_timesteps": getattr(model, "num_timesteps", None),
            "env_id": getattr(env_spec, "id", None),
            "env_kwargs": getattr(env_spec, "kwargs", None),
        },
    )
    try:
        for e in range(n_envs):
            dones = buffer.dones[order, e] > 0.5
            timeouts = buffer.timeouts[order, e] > 0.5
            ends = np.flatnonzero(dones)
            starts = np.concatenate([[0], ends + 1])[: len(ends)].astype(int)
            bounds = [(int(a), int(b)) for a, b in zip(starts, ends + 1, strict=True)]
            if len(ends) == 0 or ends[-1] + 1 < len(order):
                bounds.append((int(ends[-1] + 1) if len(ends) else 0, len(order)))
            for k, (a, b) in enumerate(bounds):
                rows = order[a:b]
                finished = bool(dones[b - 1])
                obs = take(buffer.observations, rows, e)
                missing = False
                if not optimize:
                    last = take(buffer.next_observations, rows[-1:], e)
                elif finished:
                    last = take(buffer.observations, rows[-1:], e)  # terminal obs not kept
                    missing = True
                else:
                    last = take(buffer.observations, (rows[-1:] + 1) % size, e)
                terms = dones[a:b] & ~timeouts[a:b]
                truncs = dones[a:b] & timeouts[a:b]
                if not finished:
                    truncs[-1] = True  # a running episode, cut where the buffer ends
                actions = _unscale(buffer.actions[rows, e].reshape(len(rows), -1), act_space)
                if isinstance(act_space, spaces.Box):
                    actions = actions.reshape(len(rows), *act_space.shape)
                writer.write_episode(
                    _Episode(
                        observations=cat(obs, last),
                        actions=actions,
                        rewards=buffer.rewards[rows, e].astype(np.float64),
                        terminations=terms,
                        truncations=truncs,
                        attrs={
                            "env_index": e,
                            "starts_mid_episode": bool(buffer.full and k == 0),
                            "terminal_observation_missing": missing,
                        },
                    )
                )
    except BaseException:
        writer.finish("failed")
        raise
    writer.finish("complete")
    return writer.dataset()


# --------------------------------------------------------------------------------------------- #
# loading and validation
# --------------------------------------------------------------------------------------------- #


def _local_ids(root: Path) -> list[str]:
    ids = []
    if root.is_dir():
        for meta in sorted(root.glob("**/data/metadata.json")):
            ids.append(meta.parent.parent.relative_to(root).as_posix())
    return ids


def load(
    id_or_dataset: Any,
    *,
    data_path: str | os.PathLike | None = None,
    check: bool = True,
):
    """Open a dataset by id (or pass a ``MinariDataset`` through) and, by default, validate it.

    :param id_or_dataset: a dataset id, a dataset folder, or a ``minari.MinariDataset``
    :param data_path: datasets root folder (default: ``MINARI_DATASETS_PATH``, else
        ``~/.minari/datasets``)
    :param check: run :func:`validate` (structure of every episode; reads no frames but the last)
    :return: the ``minari.MinariDataset``
    :raises DatasetError: unknown id, unreadable metadata or data, inconsistent episodes
    """
    import minari

    if isinstance(id_or_dataset, minari.MinariDataset):
        dataset = id_or_dataset
    else:
        if isinstance(id_or_dataset, os.PathLike) or (
            isinstance(id_or_dataset, str) and os.path.isdir(id_or_dataset)
        ):
            folder = Path(id_or_dataset)
            name = str(id_or_dataset)
        else:
            _check_dataset_id(id_or_dataset)
            root = _datasets_root(data_path)
            folder = root / id_or_dataset
            name = id_or_dataset
            if not (folder / "data").is_dir():
                known = _local_ids(root)
                raise DatasetError(
                    f"unknown dataset {name!r}: not found under {root}"
                    + (f"; local datasets: {', '.join(known)}" if known else "; no local datasets")
                )
        data_dir = folder / "data" if (folder / "data").is_dir() else folder
        meta_path = data_dir / _METADATA_FILE
        try:
            with open(meta_path) as f:
                json.load(f)
        except FileNotFoundError:
            raise DatasetError(f"dataset {name!r}: no {_METADATA_FILE} in {data_dir}") from None
        except (OSError, ValueError) as exc:
            raise DatasetError(f"dataset {name!r}: corrupt {_METADATA_FILE}: {exc}") from exc
        try:
            dataset = minari.MinariDataset(data_dir)
        except Exception as exc:  # noqa: BLE001 - Minari raises many kinds
            raise DatasetError(f"dataset {name!r}: cannot be opened by Minari: {exc}") from exc
    if check:
        validate(dataset)
    return dataset


def _space_leaves(space: spaces.Space, prefix: str = "") -> dict[str, spaces.Space]:
    if isinstance(space, spaces.Dict):
        out: dict[str, spaces.Space] = {}
        for key, sub in space.spaces.items():
            out.update(_space_leaves(sub, f"{prefix}{key}/"))
        return out
    return {prefix.rstrip("/"): space}


def _obs_items(group: h5py.Group | h5py.Dataset, prefix: str = "") -> dict[str, Any]:
    if isinstance(group, h5py.Dataset):
        return {prefix.rstrip("/"): group}
    out: dict[str, Any] = {}
    for key in group:
        out.update(_obs_items(group[key], f"{prefix}{key}/"))
    return out


def _describe_image(space: spaces.Space) -> str:
    shape = tuple(space.shape or ())
    if len(shape) == 3:
        h, w = (shape[0], shape[1]) if shape[-1] in (1, 3, 4) else (shape[1], shape[2])
        return f"{h}x{w} images {shape}"
    return f"shape {shape}"


def check_spaces(
    dataset: Any,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> None:
    """Raise :class:`DatasetError` if ``dataset``'s spaces do not fit the given (env / model) ones.

    Observations fit if they are equal up to SB3's channel-first transpose of images; Box actions
    fit if shape and bounds are equal.
    """
    name = dataset.id
    if observation_space is not None:
        ds_leaves = _space_leaves(dataset.observation_space)
        want_leaves = _space_leaves(observation_space)
        if set(ds_leaves) != set(want_leaves):
            raise DatasetError(
                f"dataset {name!r}: observation keys {sorted(ds_leaves)} do not match "
                f"{sorted(want_leaves)}"
            )
        for key, want in want_leaves.items():
            have = ds_leaves[key]
            label = f"observation {key!r}" if key else "observation"
            if type(have) is not type(want) or getattr(have, "dtype", None) != getattr(
                want, "dtype", None
            ):
                raise DatasetError(f"dataset {name!r}: {label} space {have} does not match {want}")
            try:
                _layout_converter(have, want, label)
            except DatasetError:
                raise DatasetError(
                    f"dataset {name!r}: {label} has {_describe_image(have)}, but the env/model "
                    f"expects {_describe_image(want)}"
                ) from None
    if action_space is not None:
        have = dataset.action_space
        same = type(have) is type(action_space) and have.shape == action_space.shape
        if same and isinstance(have, spaces.Box):
            same = bool(
                np.allclose(have.low, action_space.low)
                and np.allclose(have.high, action_space.high)
            )
        elif same:
            same = have == action_space
        if not same:
            raise DatasetError(
                f"dataset {name!r}: action space {have} does not match the env/model's "
                f"{action_space}"
            )


def validate(
    dataset: Any,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> None:
    """Check a dataset's structure (and its fit to the given spaces) without reading its frames.

    Every episode must open and hold T >= 1 actions, rewards, terminations and truncations and
    T + 1 observations of the dataset's observation shape; the episode step counts must add up
    to the metadata's ``total_steps``. The last frame of every episode is read, which catches an
    HDF5 file cut short.

    :raises DatasetError: naming the dataset, the episode and the problem
    """
    name = dataset.id
    check_spaces(dataset, observation_space, action_space)
    storage = dataset.storage
    path = Path(storage.data_path) / _MAIN_FILE
    leaves = _space_leaves(dataset.observation_space)
    act_shape = tuple(getattr(dataset.action_space, "shape", None) or ())
    total = 0
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise DatasetError(f"dataset {name!r}: corrupt or truncated {path.name}: {exc}") from exc
    with f:
        for i in dataset.episode_indices:
            where = f"dataset {name!r}, episode {int(i)}"
            try:
                g = f[f"episode_{int(i)}"]
                items = _obs_items(g["observations"])
                n = len(g["rewards"])
                lengths = {
                    "actions": len(g["actions"]),
                    "terminations": len(g["terminations"]),
                    "truncations": len(g["truncations"]),
                }
                first_obs = next(iter(items.values()))
                first_obs[-1]  # read the last frame: fails on data cut short
                stored_steps = g.attrs.get("total_steps")
                act_ds_shape = tuple(g["actions"].shape[1:])
            except KeyError as exc:
                raise DatasetError(f"{where}: missing or unreadable ({exc})") from exc
            except (OSError, RuntimeError, ValueError) as exc:
                raise DatasetError(f"{where}: corrupt or truncated data ({exc})") from exc
            if n < 1:
                raise DatasetError(f"{where}: has no steps")
            for key, length in lengths.items():
                if length != n:
                    raise DatasetError(f"{where}: {length} {key} but {n} rewards")
            if set(items) != set(leaves):
                raise DatasetError(f"{where}: observation keys {sorted(items)} != {sorted(leaves)}")
            for key, ds in items.items():
                label = f"observations {key!r}" if key else "observations"
                if len(ds) != n + 1:
                    raise DatasetError(
                        f"{where}: {len(ds)} {label} for {n} steps (expected {n + 1})"
                    )
                want = tuple(leaves[key].shape or ())
                if want and tuple(ds.shape[1:]) != want:
                    raise DatasetError(
                        f"{where}: {label} of shape {tuple(ds.shape[1:])}, the dataset's space "
                        f"says {want} (JPEG-encoded or foreign frames?)"
                    )
            if act_shape and act_ds_shape != act_shape:
                raise DatasetError(
                    f"{where}: actions of shape {act_ds_shape}, expected {act_shape}"
                )
            if stored_steps is not None and int(stored_steps) != n:
                raise DatasetError(
                    f"{where}: total_steps attribute {int(stored_steps)} != {n} steps"
                )
            total += n
    if len(dataset.episode_indices) == storage.total_episodes and total != storage.total_steps:
        raise DatasetError(
            f"dataset {name!r}: episodes hold {total} steps, metadata says {storage.total_steps}"
        )


def dataset_env_kwargs(dataset: Any) -> dict[str, Any]:
    """The ``gym.make`` keyword arguments a dataset was recorded with (empty if unknown)."""
    dataset = load(dataset, check=False)
    q2 = dataset.storage.metadata.get("q2opt", {}) or {}
    kwargs = q2.get("env_kwargs")
    if kwargs is None and dataset.env_spec is not None:
        kwargs = dataset.env_spec.kwargs
    return dict(kwargs or {})


# --------------------------------------------------------------------------------------------- #
# streaming sampler
# --------------------------------------------------------------------------------------------- #


def _available_memory() -> int:
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 4 << 30


class _FrameStore:
    """Frames of one observation key across all episodes, fetched by global frame index.

    Global frame ``F_e + t`` is frame ``t`` of episode ``e``. A direct-mapped cache of
    ``capacity`` frames (slot ``g % capacity``) holds frames already read; with
    ``capacity == total frames`` (the dataset fits the budget) every frame is read from disk at
    most once and later batches are one vectorised gather. Frames are kept in the target layout
    (e.g. SB3's channel-first), uint8 as stored.
    """

    def __init__(
        self,
        reader: _EpisodeReader,
        key: str,
        frame_offsets: np.ndarray,
        dtype: np.dtype,
        convert: Callable[[np.ndarray], np.ndarray],
        target_shape: tuple[int, ...],
        capacity: int,
    ):
        self.reader = reader
        self.key = key
        self.offsets = frame_offsets  # (E + 1,) first global frame of each episode, then total
        self.total = int(frame_offsets[-1])
        self.convert = convert
        self.shape = target_shape
        self.dtype = dtype
        self.capacity = max(1, min(int(capacity), self.total))
        self.slab = np.empty((self.capacity, *target_shape), dtype=dtype)
        self.tags = np.full(self.capacity, -1, dtype=np.int64)
        self.disk_reads = 0  # frames read from disk (for tests and benchmarks)

    @property
    def fully_cached(self) -> bool:
        return self.capacity == self.total

    def preload(self) -> None:
        """Read every frame (only when they all fit)."""
        if not self.fully_cached:
            return
        for e in range(len(self.offsets) - 1):
            a, b = int(self.offsets[e]), int(self.offsets[e + 1])
            if (self.tags[a:b] == np.arange(a, b)).all():
                continue
            self.slab[a:b] = self.convert(self.reader.read(e, self.key, None))
            self.tags[a:b] = np.arange(a, b)
            self.disk_reads += b - a

    def gather(self, frames: np.ndarray) -> np.ndarray:
        slots = frames % self.capacity
        hit = self.tags[slots] == frames
        if hit.all():
            return self.slab[slots]
        out = np.empty((len(frames), *self.shape), dtype=self.dtype)
        out[hit] = self.slab[slots[hit]]
        miss_pos = np.flatnonzero(~hit)
        wanted = np.unique(frames[miss_pos])  # sorted
        episodes = np.searchsorted(self.offsets, wanted, side="right") - 1
        read = np.empty((len(wanted), *self.shape), dtype=self.dtype)
        for e in np.unique(episodes):
            sel = np.flatnonzero(episodes == e)
            local = wanted[sel] - self.offsets[e]
            read[sel] = self.convert(self.reader.read(int(e), self.key, local))
        self.disk_reads += len(wanted)
        out[miss_pos] = read[np.searchsorted(wanted, frames[miss_pos])]
        # cache what was read; where two frames share a slot keep the later one
        slot_w = wanted % self.capacity
        _, last = np.unique(slot_w[::-1], return_index=True)
        keep = len(slot_w) - 1 - last
        self.slab[slot_w[keep]] = read[keep]
        self.tags[slot_w[keep]] = wanted[keep]
        return out


class _EpisodeReader:
    """Reads episode arrays through ``main_data.hdf5`` (opened once), with an LRU of open groups."""

    def __init__(self, path: Path, episode_indices: np.ndarray, max_open: int = 512):
        self.path = path
        self.ids = episode_indices
        self.file = h5py.File(path, "r")
        self.max_open = max_open
        self._open: OrderedDict[int, h5py.Group] = OrderedDict()

    def group(self, e: int) -> h5py.Group:
        g = self._open.get(e)
        if g is None:
            g = self.file[f"episode_{int(self.ids[e])}"]
            self._open[e] = g
            if len(self._open) > self.max_open:
                _, old = self._open.popitem(last=False)
                old_file = old.file
                del old
                if old_file != self.file:
                    old_file.close()
        else:
            self._open.move_to_end(e)
        return g

    def read(self, e: int, key: str, local: np.ndarray | None) -> np.ndarray:
        ds = self.group(e)["observations"]
        for part in key.split("/") if key else ():
            ds = ds[part]
        if local is None:
            return ds[()]
        if len(local) == 1:
            return ds[int(local[0])][None]
        return ds[np.asarray(local, dtype=np.int64)]

    def close(self) -> None:
        for g in self._open.values():
            if g.file != self.file:
                g.file.close()
        self._open.clear()
        self.file.close()


class DatasetReplay:
    """A buffer-like, disk-streaming sampler over a Minari dataset, for offline training.

    Drop-in for ``model.replay_buffer`` in SB3 off-policy ``train()``: ``sample(batch_size, env)``
    returns ``ReplayBufferSamples`` (``DictReplayBufferSamples`` for dict observations) with
    observations, actions (scaled to [-1, 1] for Box spaces, as SB3 buffers store them),
    next observations (frame ``t + 1`` of the same episode: each frame is stored once), dones
    (terminations only: a truncated episode end bootstraps, as with SB3's
    ``handle_timeout_termination``) and rewards, as torch tensors on ``device``.

    Transitions are drawn uniformly. Small per-step arrays (actions, rewards, dones, low-dimensional
    observations) are read at construction; image frames are read on demand and kept in a cache
    of at most ``cache_bytes``: a dataset that fits is read from disk once, a larger one is
    streamed.

    :param dataset: a ``MinariDataset`` or a dataset id
    :param observation_space: the model's observation space (channel-first images are served
        channel-first); default the dataset's
    :param action_space: the model's action space; default the dataset's
    :param device: torch device for the tensors ("auto": CUDA if available)
    :param cache_bytes: frame cache budget in bytes ("auto": half the available memory)
    :param preload: read all frames at construction when they fit the cache
    :param seed: seed of the sampling generator
    """

    def __init__(
        self,
        dataset: Any,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        device: th.device | str = "auto",
        cache_bytes: int | str = "auto",
        preload: bool = False,
        seed: int | None = None,
    ):
        from stable_baselines3.common.utils import get_device

        self.dataset = load(dataset)
        name = self.dataset.id
        self.observation_space = observation_space or self.dataset.observation_space
        self.action_space = action_space or self.dataset.action_space
        check_spaces(self.dataset, self.observation_space, self.action_space)
        self.device = get_device(device)
        self.rng = np.random.default_rng(seed)
        self.n_envs = 1
        self.full = True
        self.pos = 0
        main = Path(self.dataset.storage.data_path) / _MAIN_FILE
        ids = np.asarray(self.dataset.episode_indices, dtype=np.int64)
        if len(ids) == 0:
            raise DatasetError(f"dataset {name!r}: has no episodes to sample from")
        self._reader = _EpisodeReader(main, ids)

        acts, rews, dones, lengths = [], [], [], []
        for e in range(len(ids)):
            g = self._reader.group(e)
            acts.append(g["actions"][()])
            rews.append(g["rewards"][()])
            dones.append(g["terminations"][()])
            lengths.append(len(rews[-1]))
        lengths_arr = np.asarray(lengths, dtype=np.int64)
        self.total_steps = int(lengths_arr.sum())
        self.buffer_size = self.total_steps
        # transition k of episode e, step t: frames F_e + t and F_e + t + 1 (F_e = sum of T + 1)
        frame_offsets = np.concatenate([[0], np.cumsum(lengths_arr + 1)])
        episode_of = np.repeat(np.arange(len(ids)), lengths_arr)
        step_of = np.arange(self.total_steps) - np.repeat(
            np.concatenate([[0], np.cumsum(lengths_arr)[:-1]]), lengths_arr
        )
        self._frame = frame_offsets[episode_of] + step_of
        actions = np.concatenate(acts).reshape(self.total_steps, -1)
        if isinstance(self.action_space, spaces.Box):
            low = self.action_space.low.reshape(-1).astype(np.float64)
            high = self.action_space.high.reshape(-1).astype(np.float64)
            if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
                actions = 2.0 * (actions - low) / (high - low) - 1.0  # SB3's scale_action
        self._actions = actions.astype(np.float32)
        self._rewards = np.concatenate(rews).astype(np.float32).reshape(-1, 1)
        self._dones = np.concatenate(dones).astype(np.float32).reshape(-1, 1)

        ds_leaves = _space_leaves(self.dataset.observation_space)
        want_leaves = _space_leaves(self.observation_space)
        if cache_bytes == "auto":
            budget = _available_memory() // 2
        elif isinstance(cache_bytes, (int, np.integer)) and cache_bytes >= 0:
            budget = int(cache_bytes)
        else:
            raise ValueError(f"cache_bytes must be 'auto' or an int >= 0, got {cache_bytes!r}")
        total_frames = int(frame_offsets[-1])
        self._stores: dict[str, _FrameStore] = {}
        for key, want in want_leaves.items():
            have = ds_leaves[key]
            frame_bytes = int(np.prod(want.shape or (1,))) * np.dtype(want.dtype).itemsize
            # low-dimensional observations (not images) are read whole at construction
            small = len(want.shape or ()) < 3 and frame_bytes * total_frames <= (64 << 20)
            capacity = total_frames if small else budget // max(1, frame_bytes)
            store = _FrameStore(
                self._reader,
                key,
                frame_offsets,
                np.dtype(want.dtype),
                _layout_converter(have, want, f"observation {key!r}"),
                tuple(want.shape or ()),
                max(1, capacity),
            )
            if small or preload:
                store.preload()
            self._stores[key] = store
        self._is_dict = isinstance(self.observation_space, spaces.Dict)

    def size(self) -> int:
        """Number of transitions."""
        return self.total_steps

    def seed(self, seed: int | None) -> None:
        """Reseed the sampling generator."""
        self.rng = np.random.default_rng(seed)

    @property
    def disk_reads(self) -> int:
        """Frames read from disk so far, all observation keys together."""
        return sum(s.disk_reads for s in self._stores.values())

    @property
    def fully_cached(self) -> bool:
        """Whether every frame fits the cache (then each is read from disk at most once)."""
        return all(s.fully_cached for s in self._stores.values())

    def add(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError(f"DatasetReplay of dataset {self.dataset.id!r} is read-only (offline)")

    def transitions(self, indices: np.ndarray) -> dict[str, Any]:
        """The transitions at ``indices`` (0 .. size-1, episodes in order) as numpy arrays."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= self.total_steps):
            raise IndexError(f"transition indices must be in [0, {self.total_steps})")
        frames = self._frame[indices]
        both = np.concatenate([frames, frames + 1])
        n = len(indices)
        obs, next_obs = {}, {}
        for key, store in self._stores.items():
            got = store.gather(both)
            obs[key], next_obs[key] = got[:n], got[n:]
        if not self._is_dict:
            obs, next_obs = obs[""], next_obs[""]
        return {
            "observations": obs,
            "actions": self._actions[indices],
            "next_observations": next_obs,
            "dones": self._dones[indices],
            "rewards": self._rewards[indices],
        }

    def sample(self, batch_size: int, env: Any = None):
        """Sample ``batch_size`` transitions uniformly (with replacement), SB3-style.

        :param batch_size: number of transitions
        :param env: SB3 ``VecNormalize`` to normalise observations and rewards, or None
        :return: ``ReplayBufferSamples`` or ``DictReplayBufferSamples``
        """
        from stable_baselines3.common.type_aliases import (
            DictReplayBufferSamples,
            ReplayBufferSamples,
        )

        idx = self.rng.integers(0, self.total_steps, size=int(batch_size))
        t = self.transitions(idx)
        obs, next_obs, rewards = t["observations"], t["next_observations"], t["rewards"]
        if env is not None:
            obs = env.normalize_obs(obs)
            next_obs = env.normalize_obs(next_obs)
            rewards = env.normalize_reward(rewards).astype(np.float32)

        def to_torch(x: np.ndarray) -> th.Tensor:
            return th.from_numpy(np.ascontiguousarray(x)).to(self.device)

        if self._is_dict:
            return DictReplayBufferSamples(
                observations={k: to_torch(v) for k, v in obs.items()},
                actions=to_torch(t["actions"]),
                next_observations={k: to_torch(v) for k, v in next_obs.items()},
                dones=to_torch(t["dones"]),
                rewards=to_torch(rewards),
            )
        return ReplayBufferSamples(
            observations=to_torch(obs),
            actions=to_torch(t["actions"]),
            next_observations=to_torch(next_obs),
            dones=to_torch(t["dones"]),
            rewards=to_torch(rewards),
        )

    def close(self) -> None:
        """Close the dataset's files."""
        self._reader.close()

    def __iter__(self) -> Iterator[Any]:  # pragma: no cover - not a sequence
        raise TypeError("DatasetReplay is sampled with sample(batch_size), not iterated")


# --------------------------------------------------------------------------------------------- #
# offline training
# --------------------------------------------------------------------------------------------- #


def learn_offline(
    model: Any,
    dataset: Any,
    gradient_steps: int,
    callback: Any = None,
    progress_bar: bool = False,
    *,
    chunk_size: int | None = None,
    log_interval: int = 1000,
    cache_bytes: int | str = "auto",
):
    """Train an SB3 off-policy model (``Q2Opt``) from a dataset, with no env step.

    Validates the dataset against ``model.observation_space`` / ``model.action_space`` first,
    then swaps a :class:`DatasetReplay` in as ``model.replay_buffer`` (the original is restored
    afterwards) and calls ``model.train(gradient_steps=chunk, batch_size=model.batch_size)`` until
    ``gradient_steps`` are done. ``model.num_timesteps`` is unchanged; callbacks get
    ``on_training_start``, one ``on_step`` per chunk (per gradient step by default when a
    callback is given, so ``EvalCallback(eval_freq=N)`` evaluates every N gradient steps; a False
    return stops training) and ``on_training_end``.

    :param model: the model to train (any SB3 ``OffPolicyAlgorithm`` whose ``train`` samples
        from ``self.replay_buffer``)
    :param dataset: a ``MinariDataset`` or a dataset id
    :param gradient_steps: number of gradient steps
    :param callback: SB3 callback(s)
    :param progress_bar: show a tqdm progress bar over gradient steps
    :param chunk_size: gradient steps per ``train`` call (default 1 with a callback, else 50)
    :param log_interval: dump the logger every this many gradient steps
    :param cache_bytes: frame cache budget of the sampler (see :class:`DatasetReplay`)
    :return: the model
    :raises DatasetError: the dataset is unknown, corrupt, or does not fit the model
    """
    from stable_baselines3.common.utils import configure_logger

    if isinstance(gradient_steps, bool) or not isinstance(gradient_steps, (int, np.integer)):
        raise ValueError(f"gradient_steps must be an int >= 1, got {gradient_steps!r}")
    if gradient_steps < 1:
        raise ValueError(f"gradient_steps must be an int >= 1, got {gradient_steps!r}")
    if chunk_size is not None and (not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1):
        raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
    ds = load(dataset)
    validate(ds, model.observation_space, model.action_space)
    seed = getattr(model, "seed", None)
    replay = DatasetReplay(
        ds,
        model.observation_space,
        model.action_space,
        device=model.device,
        cache_bytes=cache_bytes,
        seed=None if seed is None else int(seed) + 7919,
    )
    if getattr(model, "_logger", None) is None:
        model.set_logger(configure_logger(model.verbose, model.tensorboard_log, "offline", True))
    chunk = int(chunk_size or (1 if callback is not None else 50))
    cb = model._init_callback(callback, progress_bar=False)
    pbar = None
    if progress_bar:
        from tqdm.auto import tqdm

        pbar = tqdm(total=int(gradient_steps), desc=f"offline {ds.id}", unit="step")
    saved = model.replay_buffer
    num_timesteps = model.num_timesteps
    model.replay_buffer = replay
    done = 0
    next_log = log_interval
    try:
        cb.on_training_start(locals(), globals())
        while done < gradient_steps:
            n = min(chunk, int(gradient_steps) - done)
            model._update_current_progress_remaining(done, int(gradient_steps))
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
