"""PyBullet's own ``KukaDiverseObjectEnv`` as a benchmark anchor, without the retired ``gym``.

``pybullet_envs.bullet.kuka_diverse_object_gym_env`` (shipped in the pybullet wheel) imports
``gym``, ``gym.spaces``, ``gym.utils.seeding`` and ``pkg_resources.parse_version``, and its
package ``__init__`` files import ``gym.envs.registration`` and a dozen other envs.
:func:`install_stand_ins` puts minimal replacements for exactly those names into
``sys.modules`` (only where the real module is missing), and
:func:`load_kuka_diverse_object_env` imports the env module without running the
``pybullet_envs`` package ``__init__`` files. Nothing in the anchor's own code is changed: its
physics, rendering and grasp routine are what PyBullet ships.

The anchor uses pybullet's global client (``p.connect(p.DIRECT)`` and module-level calls), so it
must be the only pybullet user of its process: the benchmarks run it in a subprocess of its own.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import os
import re
import sys
import types
from typing import Any

import gymnasium.spaces
import numpy as np

# What the anchor's code needs from the old gym (0.21-era API).
_GYM_VERSION = "0.21.0"


def _parse_version(version: str) -> tuple[int, ...]:
    """``pkg_resources.parse_version`` stand-in: the leading dotted integers, for comparisons."""
    return tuple(int(x) for x in re.findall(r"\d+", str(version).split("+")[0])[:4])


class _Env:
    """``gym.Env`` stand-in: the anchor defines everything it uses (seed, reset, step)."""

    metadata: dict[str, Any] = {}
    reward_range = (-float("inf"), float("inf"))
    spec = None

    def close(self) -> None:
        pass


def _np_random(seed: int | None = None):
    """``gym.utils.seeding.np_random`` stand-in: ``(numpy Generator, seed)``."""
    seed = int(np.random.SeedSequence(seed).entropy) if seed is None else int(seed)
    return np.random.default_rng(seed), seed


def install_stand_ins() -> None:
    """Install ``gym``, ``gym.spaces``, ``gym.utils.seeding``, ``gym.envs.registration`` and
    ``pkg_resources`` stand-ins in ``sys.modules``, each only where no real module is importable."""
    if importlib.util.find_spec("gym") is None and "gym" not in sys.modules:
        gym = types.ModuleType("gym")
        gym.__version__ = _GYM_VERSION
        gym.Env = _Env
        gym.spaces = gymnasium.spaces
        utils = types.ModuleType("gym.utils")
        seeding = types.ModuleType("gym.utils.seeding")
        seeding.np_random = _np_random
        utils.seeding = seeding
        envs = types.ModuleType("gym.envs")
        registration = types.ModuleType("gym.envs.registration")
        registration.register = lambda *args, **kwargs: None
        registration.registry = {}
        registration.make = registration.spec = _unavailable
        envs.registration = registration
        gym.utils, gym.envs = utils, envs
        sys.modules.update(
            {
                "gym": gym,
                "gym.spaces": gymnasium.spaces,
                "gym.utils": utils,
                "gym.utils.seeding": seeding,
                "gym.envs": envs,
                "gym.envs.registration": registration,
            }
        )
    if importlib.util.find_spec("pkg_resources") is None and "pkg_resources" not in sys.modules:
        pkg = types.ModuleType("pkg_resources")
        pkg.parse_version = _parse_version
        sys.modules["pkg_resources"] = pkg


def _unavailable(*args: Any, **kwargs: Any) -> Any:
    raise RuntimeError("the gym stand-in of benchmarks/_anchor.py has no env registry")


def load_kuka_diverse_object_env() -> type:
    """Import and return ``KukaDiverseObjectEnv`` from the pybullet wheel's ``pybullet_envs``."""
    install_stand_ins()
    spec = importlib.util.find_spec("pybullet_envs")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("pybullet_envs (part of the pybullet wheel) is not installed")
    root = list(spec.submodule_search_locations)[0]
    # Empty package objects so that importing the submodules skips the package __init__ files
    # (which import gym's registry and every other pybullet env).
    for name, path in (
        ("pybullet_envs", root),
        ("pybullet_envs.bullet", os.path.join(root, "bullet")),
    ):
        if name not in sys.modules:
            pkg = types.ModuleType(name)
            pkg.__path__ = [path]
            sys.modules[name] = pkg
    # kukaGymEnv prints its directory on import; keep the benchmark's output clean.
    with contextlib.redirect_stdout(io.StringIO()):
        module = importlib.import_module("pybullet_envs.bullet.kuka_diverse_object_gym_env")
    return module.KukaDiverseObjectEnv


def make_anchor(image_size: int, num_objects: int = 10, max_steps: int = 20) -> Any:
    """The anchor as issue #2 states it: continuous actions, no height hack, 20 steps."""
    env_cls = load_kuka_diverse_object_env()
    return env_cls(
        renders=False,
        isDiscrete=False,
        removeHeightHack=True,
        maxSteps=max_steps,
        numObjects=num_objects,
        width=image_size,
        height=image_size,
    )
