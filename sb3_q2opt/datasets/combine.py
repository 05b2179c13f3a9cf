"""Several recorded datasets as one: :func:`combine`.

``minari.combine_datasets`` (Minari 0.5) writes the combined episodes through a new storage with
its default ``jpeg_encoding=True``, so the raw uint8 frames (32×32 and more) that
:func:`~sb3_q2opt.datasets.collect` records come back JPEG-encoded (lossy, and refused by
:func:`~sb3_q2opt.datasets.validate`).
:func:`combine` copies each episode's HDF5 group as it is stored (raw frames, one chunk per
frame) into the crash-safe episode-file layout of :mod:`~sb3_q2opt.datasets.format`, in the
order given, so that a warm start can grow by recording more episodes and combining them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import h5py
import minari

from sb3_q2opt.datasets.format import (
    _EPISODE_GROUP,
    _MAIN_FILE,
    DatasetError,
    _DatasetWriter,
    _temp_episode_path,
)
from sb3_q2opt.datasets.validate import load

__all__ = ["combine"]


def combine(
    sources: list[Any],
    dataset_id: str,
    *,
    data_path: str | os.PathLike | None = None,
    description: str | None = None,
) -> minari.MinariDataset:
    """Write the episodes of ``sources``, in order, as the new dataset ``dataset_id``.

    Each source is validated first, and all must have the first one's spaces (and env id, if
    they record one): nothing is written otherwise. The new dataset's metadata keeps the first
    source's env spec and ``q2opt`` recording details, plus a ``"sources"`` list (each source's
    id, episodes and steps). Like :func:`~sb3_q2opt.datasets.collect`, an interrupted call
    leaves a dataset that loads and holds the episodes copied so far.

    :param sources: two or more dataset ids, dataset folders or ``MinariDataset`` s
    :param dataset_id: the new dataset's id, ``(namespace/)name-v<version>``
    :param data_path: datasets root of the ids in ``sources`` and of the new dataset (default:
        ``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``)
    :param description: free text stored in the metadata
    :return: the new dataset, as loaded by Minari
    :raises DatasetError: fewer than two sources, a source that is unknown, corrupt or does not
        fit the first, or an existing ``dataset_id``
    """
    if isinstance(sources, (str, os.PathLike, minari.MinariDataset)) or len(sources) < 2:
        raise DatasetError(
            f"dataset {dataset_id!r}: combine needs a list of two or more datasets, got {sources!r}"
        )
    loaded = [load(source, data_path=data_path) for source in sources]
    first = loaded[0]
    first_env = first.spec.env_spec.id if first.spec.env_spec is not None else None
    for ds in loaded[1:]:
        name = ds.spec.dataset_id
        # equal spaces, not check_spaces' fit: a channel-first source would fit a channel-last
        # one for a model, but its frames cannot share a dataset with them
        for what, mine, theirs in (
            ("observation", ds.observation_space, first.observation_space),
            ("action", ds.action_space, first.action_space),
        ):
            if mine != theirs:
                raise DatasetError(
                    f"dataset {dataset_id!r}: {name!r} does not fit {first.spec.dataset_id!r}: "
                    f"{what} space {mine} against {theirs}"
                )
        env = ds.spec.env_spec.id if ds.spec.env_spec is not None else None
        if first_env and env and env != first_env:
            raise DatasetError(
                f"dataset {dataset_id!r}: {name!r} was recorded on {env}, "
                f"{first.spec.dataset_id!r} on {first_env}"
            )
    q2 = dict(first.storage.metadata.get("q2opt", {}) or {})
    for key in ("format_version", "layout", "status", "elapsed_s"):
        q2.pop(key, None)
    q2["collector"] = "combine"
    q2["sources"] = [
        {
            "dataset_id": ds.spec.dataset_id,
            "episodes": int(ds.total_episodes),
            "steps": int(ds.total_steps),
        }
        for ds in loaded
    ]
    writer = _DatasetWriter(
        dataset_id,
        observation_space=first.observation_space,
        action_space=first.action_space,
        env_spec=first.spec.env_spec,
        data_path=data_path,
        algorithm_name=first.storage.metadata.get("algorithm_name"),
        description=description,
        q2opt_metadata=q2,
    )
    status = "failed"
    try:
        for ds in loaded:
            with h5py.File(Path(ds.storage.data_path) / _MAIN_FILE, "r") as main:
                for i in range(int(ds.total_episodes)):
                    group = main[f"episode_{i}"]  # follows the layout's external link
                    tmp = _temp_episode_path(writer.episode_dir)
                    with h5py.File(tmp, "w", track_order=True) as out:
                        main.copy(group, out, name=_EPISODE_GROUP)
                    writer.commit(tmp, int(group.attrs.get("total_steps", len(group["rewards"]))))
        status = "complete"
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    finally:
        writer.finish(status)
    return writer.dataset()
