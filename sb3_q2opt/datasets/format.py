"""The on-disk dataset format: ids and paths, the episode file writer, crash-safe commits.

Layout (readable by :func:`minari.load_dataset`)::

    <MINARI_DATASETS_PATH>/<dataset_id>/data/
        metadata.json           Minari's dataset metadata (+ a "q2opt" section), replaced atomically
        main_data.hdf5          one HDF5 *external link* per episode: /episode_<i> -> episodes/...
        episodes/episode_0000000.hdf5   one finished episode each, Minari's episode-group layout

Every episode is written to its own file first, then made visible by atomically replacing
``main_data.hdf5`` (a small file of links) and ``metadata.json``. A writer stopped at any instant,
even by ``SIGKILL``, therefore leaves a dataset that loads and holds every episode that had
finished. Frames are stored raw (uint8, no JPEG), one HDF5 chunk per frame, so that a single
transition can be read without reading its episode.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import minari
import numpy as np
from gymnasium import spaces

# Minari's own id parser (the one its loader uses); Minari exports no public id validator.
from minari.dataset.minari_dataset import parse_dataset_id
from minari.dataset.minari_storage import MinariStorage

__all__ = [
    "DatasetError",
    "CollectionInterrupted",
    "INFO_KEYS",
    "FORMAT_VERSION",
]

#: Per-step infos kept by :func:`~sb3_q2opt.datasets.collect` by default (BinGrasp's; an env
#: that never reports one simply has it not recorded; other keys can be asked for).
INFO_KEYS: tuple[str, ...] = (
    "is_success",
    "max_contact_force",
    "high_force_contacts",
    "finger_closure",
)
#: Values recorded where an info lacks a key (e.g. the reset info, or is_success before the end).
_INFO_DEFAULTS: dict[str, Any] = {
    "is_success": False,
    "max_contact_force": 0.0,
    "finger_closure": 0.0,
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
    """Raised by :func:`~sb3_q2opt.datasets.collect` on Ctrl-C after the finished episodes were
    kept on disk.

    :param message: what happened
    :param dataset_id: the dataset's id
    :param episodes: number of finished episodes kept
    """

    def __init__(self, message: str, dataset_id: str, episodes: int):
        super().__init__(message)
        self.dataset_id = dataset_id
        self.episodes = episodes


# --------------------------------------------------------------------------------------------- #
# paths, ids, json
# --------------------------------------------------------------------------------------------- #


def _datasets_root(data_path: str | os.PathLike | None) -> Path:
    """The local datasets' root: ``data_path``, else Minari's (``MINARI_DATASETS_PATH``).

    :param data_path: an explicit root, or None
    """
    # Not minari.storage.get_dataset_path: that one creates the folder and ignores data_path.
    if data_path is not None:
        return Path(data_path)
    env_root = os.environ.get("MINARI_DATASETS_PATH")
    if env_root:
        return Path(env_root)
    return Path.home() / ".minari" / "datasets"


def _check_dataset_id(dataset_id: Any) -> str | None:
    """Raise :class:`DatasetError` unless ``dataset_id`` is ``(namespace/)name-v<version>``.

    :param dataset_id: the id to check
    :return: its namespace (None without one)
    """
    if not isinstance(dataset_id, str):
        raise DatasetError(f"dataset id must be a string, got {dataset_id!r}")
    try:
        namespace, _, _ = parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # TypeError: no version (Minari's int(None))
        namespace = dataset_id.rpartition("/")[0]
        why = (
            f": Minari's namespaces have 2 or more characters, {namespace!r} has 1"
            if len(namespace) == 1
            else ""
        )
        raise DatasetError(
            f"malformed dataset id {dataset_id!r}: expected '(namespace/)name-v<version>', "
            f"e.g. 'bingrasp/scripted-v0'{why}"
        ) from None
    return namespace


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (set, tuple)):
        return list(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return repr(obj)


def _jsonable(obj: Any) -> Any:
    """A JSON round trip of ``obj`` (tuples become lists, numpy scalars plain numbers).

    :param obj: any object; what JSON cannot hold becomes its ``repr``
    """
    return json.loads(json.dumps(obj, default=_json_default))


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, default=_json_default)
    os.replace(tmp, path)


def _make_namespaces(root: Path, namespace: str | None) -> None:
    # Minari lists namespaces by their namespace_metadata.json; create missing ones (no overwrite).
    # Not minari.namespace.create_namespace: it ignores data_path (always MINARI_DATASETS_PATH).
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
# episode files
# --------------------------------------------------------------------------------------------- #


@dataclass
class _EpisodeArrays:
    """One finished episode as stored: T steps, T + 1 observations (the reset one first).

    :param observations: (T + 1, ...) array, or one such array per key (Dict observations)
    :param actions: (T, ...) env actions
    :param rewards: (T,) float64
    :param terminations: (T,) bool
    :param truncations: (T,) bool
    :param infos: (T + 1, ...) array per info key
    :param attrs: episode attributes (None values are not stored)
    """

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


def _temp_episode_path(episode_dir: str | os.PathLike, tag: str = "") -> Path:
    """A new temporary episode file name in ``episode_dir`` (never read by Minari).

    :param episode_dir: the dataset's episode folder (:attr:`_DatasetWriter.episode_dir`)
    :param tag: a prefix of the random part (e.g. the worker)
    """
    return Path(episode_dir) / f".tmp-{tag}{uuid.uuid4().hex}.hdf5"


def _write_episode_file(path: Path, episode: _EpisodeArrays) -> None:
    """Write ``episode`` to a new HDF5 file at ``path`` (Minari's episode-group layout).

    :param path: the new file
    :param episode: the episode
    """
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


# --------------------------------------------------------------------------------------------- #
# the dataset writer
# --------------------------------------------------------------------------------------------- #


class _DatasetWriter:
    """Creates a dataset and commits finished episodes to it, crash-safe after every episode.

    Commit order for episode ``i``: its own file (written under a temporary name, then renamed),
    then ``main_data.hdf5`` with one more link (a copy, then ``os.replace``), then ``metadata.json``
    (``os.replace``). The readers trust ``metadata.json``'s ``total_episodes``, so a process killed
    between two of these steps leaves the dataset as it was after episode ``i - 1``.

    :param dataset_id: the new dataset's id (validated here)
    :param observation_space: the dataset's observation space
    :param action_space: the dataset's action space
    :param env_spec: the env's ``EnvSpec`` (stored for ``recover_environment``), or None
    :param data_path: datasets root folder (default: Minari's)
    :param algorithm_name: Minari's ``algorithm_name`` metadata
    :param description: free text stored in the metadata
    :param q2opt_metadata: entries of the metadata's "q2opt" section
    :raises DatasetError: a malformed or existing id, or spaces Minari cannot store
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
        namespace = _check_dataset_id(dataset_id)
        self.dataset_id = dataset_id
        root = _datasets_root(data_path)
        self.dataset_dir = root / dataset_id
        if self.dataset_dir.exists():
            raise DatasetError(
                f"dataset {dataset_id!r} already exists at {self.dataset_dir}; "
                "choose another id or version, or delete it (minari.delete_dataset)"
            )
        self.data_dir = self.dataset_dir / "data"
        self.data_dir.mkdir(parents=True)
        try:
            # Minari writes its own metadata (serialized spaces, data format); raw frames.
            MinariStorage.new(
                self.data_dir,
                observation_space=observation_space,
                action_space=action_space,
                data_format="hdf5",
                jpeg_encoding=False,
            )
        except Exception as exc:  # noqa: BLE001 - any unsupported space
            shutil.rmtree(self.dataset_dir, ignore_errors=True)
            raise DatasetError(
                f"dataset {dataset_id!r}: cannot store spaces {observation_space} / "
                f"{action_space} ({exc})"
            ) from exc
        _make_namespaces(root, namespace)
        self.episode_dir = self.data_dir / _EPISODE_DIR
        self.episode_dir.mkdir()
        self.main_path = self.data_dir / _MAIN_FILE
        self.meta_path = self.data_dir / _METADATA_FILE
        self.total_episodes = 0
        self.total_steps = 0
        self._bytes = 0
        self.metadata: dict[str, Any] = MinariStorage.read_raw_metadata(self.data_dir)
        self.metadata.update(
            dataset_id=dataset_id,
            minari_version=minari.__version__,
            author=["q2opt"],
            dataset_size=0.0,
        )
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
        with h5py.File(self.main_path, "w"):  # Minari's placeholder is empty, not HDF5
            pass
        self._write_metadata()

    @classmethod
    def reopen(cls, dataset_id: str, data_path: str | os.PathLike | None = None) -> _DatasetWriter:
        """The writer of an existing dataset, to append episodes after the committed ones (a
        restarted process continues its episode database).

        :raises DatasetError: no such dataset, or one not written by this writer
        """
        _check_dataset_id(dataset_id)
        self = cls.__new__(cls)
        self.dataset_id = dataset_id
        self.dataset_dir = _datasets_root(data_path) / dataset_id
        self.data_dir = self.dataset_dir / "data"
        self.episode_dir = self.data_dir / _EPISODE_DIR
        self.main_path = self.data_dir / _MAIN_FILE
        self.meta_path = self.data_dir / _METADATA_FILE
        if not self.meta_path.is_file() or not self.episode_dir.is_dir():
            raise DatasetError(f"dataset {dataset_id!r}: no q2opt dataset at {self.dataset_dir}")
        self.metadata = json.loads(self.meta_path.read_text())
        if "q2opt" not in self.metadata:
            raise DatasetError(f"dataset {dataset_id!r} was not written by q2opt; cannot append")
        self.total_episodes = int(self.metadata.get("total_episodes", 0))
        self.total_steps = int(self.metadata.get("total_steps", 0))
        self._bytes = int(float(self.metadata.get("dataset_size", 0.0)) * 1e6)
        self.metadata["q2opt"]["status"] = "collecting"
        return self

    def _write_metadata(self) -> None:
        self.metadata["total_episodes"] = self.total_episodes
        self.metadata["total_steps"] = self.total_steps
        self.metadata["dataset_size"] = round(self._bytes / 1e6, 1)
        _write_json_atomic(self.meta_path, self.metadata)

    def commit(self, temp_file: Path, n_steps: int) -> int:
        """Make the episode in ``temp_file`` episode number ``total_episodes``.

        :param temp_file: a finished episode file in ``episode_dir`` (:func:`_temp_episode_path`)
        :param n_steps: its number of steps
        :return: its episode id
        """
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
            if f"episode_{i}" in f:  # left by a process killed before its metadata update
                del f[f"episode_{i}"]
            f[f"episode_{i}"] = h5py.ExternalLink(f"{_EPISODE_DIR}/{name}", f"/{_EPISODE_GROUP}")
        os.replace(tmp_main, self.main_path)
        self.total_episodes = i + 1
        self.total_steps += int(n_steps)
        self._write_metadata()
        return i

    def write_episode(self, episode: _EpisodeArrays) -> int:
        """Write and commit one episode.

        :param episode: the episode
        :return: its episode id
        """
        tmp = _temp_episode_path(self.episode_dir)
        _write_episode_file(tmp, episode)
        return self.commit(tmp, len(episode))

    def finish(self, status: str, **extra: Any) -> None:
        """Record the final status (and ``extra`` q2opt metadata); remove leftover temp files.

        :param status: "complete", "interrupted" or "failed"
        """
        self.metadata["q2opt"]["status"] = status
        self.metadata["q2opt"].update(_jsonable(extra))
        self._write_metadata()
        for leftover in self.episode_dir.glob(".tmp-*"):
            leftover.unlink(missing_ok=True)

    def dataset(self) -> minari.MinariDataset:
        """The dataset as Minari loads it."""
        return minari.MinariDataset(self.data_dir)
