"""The former home of the dataset code, kept so that old import paths work.

Datasets now live in :mod:`sb3_q2opt.datasets` and offline training in :mod:`sb3_q2opt.offline`;
``sb3_q2opt.data.collect``, ``sb3_q2opt.data.load`` etc. are the same objects.
"""

from __future__ import annotations

from sb3_q2opt import datasets
from sb3_q2opt.datasets import *  # noqa: F403 - the old public names, re-exported
from sb3_q2opt.offline import learn_offline

__all__ = [*datasets.__all__, "learn_offline"]
