"""sb3_q2opt: QT-Opt, Q2R-Opt and Q2F-Opt (Bodnar et al.) as a Stable-Baselines3 algorithm."""

from __future__ import annotations

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "Q2Opt":
        from sb3_q2opt.q2opt import Q2Opt

        return Q2Opt
    if name in ("CnnPolicy", "MlpPolicy", "MultiInputPolicy", "Q2OptPolicy"):
        from sb3_q2opt import policies

        return getattr(policies, name)
    raise AttributeError(f"module 'sb3_q2opt' has no attribute {name!r}")


__all__ = ["Q2Opt", "Q2OptPolicy", "CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
