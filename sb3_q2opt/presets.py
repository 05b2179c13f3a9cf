"""Named sets of ``Q2Opt`` settings: ``Q2Opt("CnnPolicy", env, **PAPER)``.

``Q2Opt``'s own defaults are the CPU recipe, chosen by measurement at batch 64 (docs/results.md,
sections 0, 1 and 1f): κ = 1, Adam 1e-3, θ̄2 ← θ̄1 every 100 gradient steps, acting with θ̄1.
:data:`PAPER` is the paper's exact setting where the paper gives one (Bodnar et al.,
"Experimental Setup" and "Quantile Regression QT-Opt"): κ = 0.002 "across all of our
experiments", Adam 1e-4, batch 4096, 5000 scripted steps, then ε = 0.2, two CEM iterations of 64
samples, γ = 0.9, agents acting with θ (the parameter server's weights). The paper does not give
the target networks' schedule; :data:`PAPER` keeps the first release's (Polyak 0.005, θ̄2 lag 1000
gradient steps).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

__all__ = ["PAPER", "CPU", "PRESETS"]

#: The paper's settings (batch 4096 needs a GPU, or a lot of patience).
PAPER: MappingProxyType[str, Any] = MappingProxyType(
    {
        "kappa": 0.002,
        "learning_rate": 1e-4,
        "batch_size": 4096,
        "exploration_steps": 5000,
        "epsilon": 0.2,
        "cem_iterations": 2,
        "cem_samples": 64,
        "gamma": 0.9,
        "tau": 0.005,
        "target_lag": 1000,
        "acting_critic": "online",
    }
)

#: ``Q2Opt``'s defaults, spelled out (the CPU recipe).
CPU: MappingProxyType[str, Any] = MappingProxyType(
    {
        "kappa": 1.0,
        "learning_rate": 1e-3,
        "batch_size": 64,
        "target_lag": 100,
        "acting_critic": "average",
    }
)

#: By name, for ``q2opt train --preset NAME``.
PRESETS: MappingProxyType[str, MappingProxyType[str, Any]] = MappingProxyType(
    {"cpu": CPU, "paper": PAPER}
)
