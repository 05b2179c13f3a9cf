"""sb3_q2opt: QT-Opt, Q2R-Opt and Q2F-Opt (Bodnar et al.) as a Stable-Baselines3 algorithm.

The modules, one per part of the paper's system, are mapped in docs/algorithm.md ("Where things
are").
"""

from __future__ import annotations

from sb3_q2opt import envs  # noqa: F401 - registers sb3_q2opt/Reach-v0
from sb3_q2opt.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, Q2OptPolicy
from sb3_q2opt.q2opt import Q2Opt
from sb3_q2opt.rollout import Episode, run_episodes
from sb3_q2opt.selector import CEMConfig

__version__ = "0.1.0"

__all__ = [
    "Q2Opt",
    "Q2OptPolicy",
    "CnnPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "CEMConfig",
    "Episode",
    "run_episodes",
]
