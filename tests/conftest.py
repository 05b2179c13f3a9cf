"""Shared test envs and fixtures (as SB3 ships ``common/envs/identity_env.py``)."""

from __future__ import annotations

import pytest

from sb3_q2opt.envs import REACH_ID, ReachEnv  # noqa: F401 - shared with the test modules

#: Small Q2Opt settings that make a few hundred steps run in a second.
FAST = dict(
    batch_size=8,
    buffer_size=200,
    learning_starts=10,
    exploration_steps=10,
    exploration_policy="random",
    cem_samples=8,
    cem_elites=2,
    n_quantiles=None,
    seed=0,
)


@pytest.fixture
def reach_env():
    """The :class:`ReachEnv` class: ``reach_env(max_steps=2)`` builds one."""
    return ReachEnv


@pytest.fixture
def fast():
    """A copy of :data:`FAST`."""
    return dict(FAST)
