"""The paper's distributed system (its Figure 1): collectors, replay, Bellman updaters, a learner
and a weight store. The roles are plain classes (:mod:`.roles`); :class:`DistributedQ2Opt` runs
them, in this process (``inline=True``: one of each, reproducible for a seed) or as Ray actors.
"""

from sb3_q2opt.distributed.database import EpisodeDatabase
from sb3_q2opt.distributed.driver import DistributedQ2Opt
from sb3_q2opt.distributed.episodes import EpisodeRecord, EpisodeRecorder
from sb3_q2opt.distributed.ratelimit import SampleToInsertRatio
from sb3_q2opt.distributed.replay import EpisodeReplay
from sb3_q2opt.distributed.roles import Collector, EnvSpec, Learner, Updater, Weights

__all__ = [
    "Collector",
    "DistributedQ2Opt",
    "EnvSpec",
    "EpisodeDatabase",
    "EpisodeRecord",
    "EpisodeRecorder",
    "EpisodeReplay",
    "Learner",
    "SampleToInsertRatio",
    "Updater",
    "Weights",
]
