"""Opening and checking datasets: :func:`load`, :func:`validate`, :func:`check_spaces`."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import minari
import numpy as np
from gymnasium import spaces

from sb3_q2opt.datasets.format import (
    _MAIN_FILE,
    _METADATA_FILE,
    DatasetError,
    _check_dataset_id,
    _datasets_root,
)

__all__ = ["load", "validate", "check_spaces", "dataset_env_kwargs"]


def _local_ids(root: Path) -> list[str]:
    ids = []
    if root.is_dir():
        for meta in sorted(root.glob("**/data/metadata.json")):
            ids.append(meta.parent.parent.relative_to(root).as_posix())
    return ids


def _data_dir(id_or_folder: Any, data_path: str | os.PathLike | None) -> tuple[Path, str]:
    """(data folder, name for messages) of a dataset id or folder."""
    if isinstance(id_or_folder, os.PathLike) or (
        isinstance(id_or_folder, str) and os.path.isdir(id_or_folder)
    ):
        folder = Path(id_or_folder)
        name = str(id_or_folder)
    else:
        _check_dataset_id(id_or_folder)
        root = _datasets_root(data_path)
        folder = root / id_or_folder
        name = id_or_folder
        if not (folder / "data").is_dir():
            known = _local_ids(root)
            raise DatasetError(
                f"unknown dataset {name!r}: not found under {root}"
                + (f"; local datasets: {', '.join(known)}" if known else "; no local datasets")
            )
    return (folder / "data" if (folder / "data").is_dir() else folder), name


def load(
    id_or_dataset: Any,
    *,
    data_path: str | os.PathLike | None = None,
    check: bool = True,
) -> minari.MinariDataset:
    """Open a dataset by id (or pass a ``MinariDataset`` through) and, by default, validate it.

    :param id_or_dataset: a dataset id, a dataset folder, or a ``minari.MinariDataset``
    :param data_path: datasets root folder (default: ``MINARI_DATASETS_PATH``, else
        ``~/.minari/datasets``)
    :param check: run :func:`validate` (structure of every episode; reads no frames but the last)
    :return: the ``minari.MinariDataset``
    :raises DatasetError: unknown id, unreadable metadata or data, inconsistent episodes
    """
    if isinstance(id_or_dataset, minari.MinariDataset):
        dataset = id_or_dataset
    else:
        data_dir, name = _data_dir(id_or_dataset, data_path)
        try:
            with open(data_dir / _METADATA_FILE) as f:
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
    """The non-Dict sub-spaces of ``space`` by "a/b" key path ("" for a non-Dict space)."""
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


def _layout_converter(
    stored: spaces.Space, target: spaces.Space, what: str
) -> Callable[[np.ndarray], np.ndarray]:
    """A function mapping arrays of ``stored``'s layout (leading batch dim) to ``target``'s.

    :raises DatasetError: the shapes differ other than by an image transpose (``what`` names it)
    """
    if stored.shape == target.shape:
        return lambda x: x
    s, t = tuple(stored.shape or ()), tuple(target.shape or ())
    if len(s) == 3 and s == (t[2], t[0], t[1]):  # (C, H, W) -> (H, W, C)
        return lambda x: np.moveaxis(x, -3, -1)
    if len(s) == 3 and s == (t[1], t[2], t[0]):  # (H, W, C) -> (C, H, W)
        return lambda x: np.moveaxis(x, -1, -3)
    raise DatasetError(f"{what}: shape {s} does not match {t}")


def _describe_image(space: spaces.Space) -> str:
    shape = tuple(space.shape or ())
    if len(shape) == 3:
        h, w = (shape[0], shape[1]) if shape[-1] in (1, 3, 4) else (shape[1], shape[2])
        return f"{h}x{w} images {shape}"
    return f"shape {shape}"


def check_spaces(
    dataset: minari.MinariDataset,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> None:
    """Raise :class:`DatasetError` if ``dataset``'s spaces do not fit the given (env / model) ones.

    Observations fit if they are equal up to SB3's channel-first transpose of images; Box actions
    fit if shape and bounds are equal.

    :param dataset: the dataset
    :param observation_space: the env's / model's observation space (None: not checked)
    :param action_space: the env's / model's action space (None: not checked)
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
    dataset: minari.MinariDataset,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> None:
    """Check a dataset's structure (and its fit to the given spaces) without reading its frames.

    Every episode must open and hold T >= 1 actions, rewards, terminations and truncations and
    T + 1 observations of the dataset's observation shape; the episode step counts must add up
    to the metadata's ``total_steps``. The last frame of every episode is read, which catches an
    HDF5 file cut short.

    :param dataset: the dataset
    :param observation_space: also check the fit to this space (:func:`check_spaces`)
    :param action_space: also check the fit to this space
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
    """The ``gym.make`` keyword arguments a dataset was recorded with (empty if unknown).

    :param dataset: a dataset id, folder or ``MinariDataset``
    """
    dataset = load(dataset, check=False)
    q2 = dataset.storage.metadata.get("q2opt", {}) or {}
    kwargs = q2.get("env_kwargs")
    if kwargs is None and dataset.env_spec is not None:
        kwargs = dataset.env_spec.kwargs
    return dict(kwargs or {})
