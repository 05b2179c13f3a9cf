"""Episode datasets (Minari) for batch RL: recording, replay-buffer export, validation, streaming.

The paper trains its real-robot models offline from a database of stored episodes and runs batch-RL
experiments in simulation (section "Batch RL and Exploitation"). This package stores such episodes
as `Minari <https://minari.farama.org>`_ datasets and feeds them back to :class:`~sb3_q2opt.Q2Opt`:

* :func:`collect` (:mod:`~sb3_q2opt.datasets.collection`) records episodes of an env with a random
  policy, one of the env's own controllers or a trained model (optionally epsilon-greedy), in
  ``workers`` parallel processes;
* :func:`export_replay_buffer` (:mod:`~sb3_q2opt.datasets.export`) turns an online run's SB3 replay
  buffer into a dataset (the paper's "all transitions collected during training");
* :func:`combine` (:mod:`~sb3_q2opt.datasets.combine`) writes several datasets' episodes as one,
  frames raw (``minari.combine_datasets`` re-encodes them as JPEG);
* :func:`load` / :func:`validate` / :func:`check_spaces` (:mod:`~sb3_q2opt.datasets.validate`) open
  a dataset and check it, raising :class:`DatasetError`;
* :class:`DatasetReplay` (:mod:`~sb3_q2opt.datasets.replay`) is a disk-streaming, buffer-like
  sampler with SB3's ``sample`` signature; :func:`sb3_q2opt.offline.learn_offline` trains a model
  from a dataset with it.

The on-disk layout and its crash safety are described in :mod:`~sb3_q2opt.datasets.format`.
"""

from __future__ import annotations

from typing import Any

from sb3_q2opt.datasets.combine import combine
from sb3_q2opt.datasets.export import export_replay_buffer
from sb3_q2opt.datasets.format import INFO_KEYS, CollectionInterrupted, DatasetError
from sb3_q2opt.datasets.replay import DatasetReplay
from sb3_q2opt.datasets.validate import check_spaces, dataset_env_kwargs, load, validate

__all__ = [
    "DatasetError",
    "CollectionInterrupted",
    "INFO_KEYS",
    "collect",
    "combine",
    "export_replay_buffer",
    "load",
    "validate",
    "check_spaces",
    "dataset_env_kwargs",
    "DatasetReplay",
]


def __getattr__(name: str) -> Any:
    # Lazy: collect loads Q2Opt models (imports sb3_q2opt.q2opt), and Q2Opt imports this package.
    if name == "collect":
        from sb3_q2opt.datasets.collection import collect

        return collect
    raise AttributeError(f"module 'sb3_q2opt.datasets' has no attribute {name!r}")
