"""What acts in a collection: the policy spec, one episode of it, the episode as stored.

A policy is ``"random"``, the name of one of the env's own controllers (its ``named_policies``,
:mod:`sb3_q2opt.protocol`), a ``Q2Opt`` model ``.zip`` or an object with SB3's ``predict``. Each
episode runs through :func:`sb3_q2opt.rollout.run_episodes` with its own (reset, policy) seeds.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_q2opt.datasets.format import _INFO_DEFAULTS, DatasetError, _EpisodeArrays
from sb3_q2opt.protocol import make_named_policy, named_policies
from sb3_q2opt.q2opt import Q2Opt
from sb3_q2opt.rollout import Episode, run_episodes, stack_observations


def _make_env(env_id: str, env_kwargs: dict[str, Any], entry_point: Any = None) -> gym.Env:
    # A spawned worker starts with an empty Gymnasium registry: an id registered in the parent by
    # importing its package (e.g. ``import grasp_gym``) resolves once the package of its entry
    # point ("pkg.module:Class") is imported again. Generic: no env package is named here.
    if isinstance(entry_point, str) and env_id not in gym.registry:
        importlib.import_module(entry_point.split(":")[0].split(".")[0])
    return gym.make(env_id, **env_kwargs)


def _episode_seeds(seed: int, episodes: int) -> list[tuple[int, int]]:
    """(env reset seed, policy seed) of each scheduled episode: a function of (seed, index) only."""
    out = []
    for j in range(episodes):
        state = np.random.SeedSequence(seed, spawn_key=(j,)).generate_state(2, dtype=np.uint32)
        out.append((int(state[0]), int(state[1])))
    return out


# --------------------------------------------------------------------------------------------- #
# policies
# --------------------------------------------------------------------------------------------- #


@dataclass
class _PolicySpec:
    """What acts: ``kind`` "random", "named" (the env's ``named_policies[name]``), "model" (a
    ``Q2Opt`` .zip at ``path``) or "object" (``obj``, with SB3's ``predict``)."""

    kind: str
    name: str | None = None
    path: str | None = None
    obj: Any = None
    deterministic: bool = True
    #: binary dimensions' on-probabilities of its random actions (None: uniform samples)
    random_binary_probs: tuple[float, ...] | None = None

    def describe(self) -> str:
        if self.kind == "model":
            return f"model:{self.path}"
        if self.kind == "object":
            return f"object:{type(self.obj).__module__}.{type(self.obj).__qualname__}"
        return self.name or self.kind


_POLICY_CHOICES = (
    "'random', one of the env's named policies, a path to a model .zip, or an object with "
    "SB3's predict()"
)


def _parse_policy(policy: Any, dataset_id: str, deterministic: bool) -> _PolicySpec:
    if isinstance(policy, (str, os.PathLike)):
        text = os.fspath(policy)
        if text == "random":
            return _PolicySpec("random")
        if text.endswith(".zip"):
            if not os.path.isfile(text):
                raise DatasetError(f"dataset {dataset_id!r}: policy model {text!r} does not exist")
            return _PolicySpec("model", path=os.path.abspath(text), deterministic=deterministic)
        return _PolicySpec("named", name=text, deterministic=deterministic)
    if callable(getattr(policy, "predict", None)):
        return _PolicySpec("object", obj=policy, deterministic=deterministic)
    raise DatasetError(
        f"dataset {dataset_id!r}: policy {policy!r} has no predict(); expected {_POLICY_CHOICES}"
    )


def _check_named_policy(spec: _PolicySpec, env: gym.Env, env_id: str, dataset_id: str) -> None:
    """Raise :class:`DatasetError` unless ``env`` offers ``spec.name`` and it can drive ``env``."""
    offered = named_policies(env)
    if spec.name not in offered:
        raise DatasetError(
            f"dataset {dataset_id!r}: unknown policy {spec.name!r}: env {env_id!r} offers "
            f"{', '.join(map(repr, sorted(offered))) or 'no named policies'}; expected "
            f"{_POLICY_CHOICES}"
        )
    try:
        make_named_policy(env, spec.name, 0)
    except ValueError as exc:  # e.g. an env configuration the controller cannot drive
        raise DatasetError(f"dataset {dataset_id!r}: policy {spec.name!r}: {exc}") from exc


class _Actor:
    """Runs the episodes of one env from a :class:`_PolicySpec`, each with its own seeds."""

    def __init__(self, spec: _PolicySpec, env: gym.Env, epsilon: float):
        self.spec = spec
        self.env = env
        self.epsilon = epsilon
        self.model: Any = spec.obj
        if spec.kind == "model":
            self.model = Q2Opt.load(spec.path, device="cpu")

    def run(self, reset_seed: int, policy_seed: int) -> Episode:
        """One episode: env reset with ``reset_seed``; policy, random actions and epsilon draws
        driven by ``policy_seed``."""
        rng = np.random.default_rng(policy_seed)
        self.env.action_space.seed(int(rng.integers(2**31)))
        policy = self.model
        if self.spec.kind == "named":  # a fresh controller per episode, seeded by it
            policy = make_named_policy(self.env, self.spec.name, policy_seed)
        (episode,) = run_episodes(
            self.env,
            policy,
            1,
            seeds=[reset_seed],
            deterministic=self.spec.deterministic,
            epsilon=self.epsilon,
            rng=rng,
            random_binary_probs=self.spec.random_binary_probs,
            record_observations=True,
        )
        return episode


def _info_arrays(infos: list[dict[str, Any]], keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """One (T + 1,) array per info key the env reported at least once (defaults where absent)."""
    out: dict[str, np.ndarray] = {}
    for key in keys:
        present = [info[key] for info in infos if key in info]
        if not present:  # never reported by this env: not recorded
            continue
        default = _INFO_DEFAULTS.get(key)
        if default is None:
            default = np.zeros_like(np.asarray(present[0]))
        values = [np.asarray(info.get(key, default)) for info in infos]
        dtype = np.result_type(*[np.asarray(default)] + values)
        out[key] = np.stack(values).astype(dtype)
    return out


def _stored(episode: Episode, info_keys: tuple[str, ...], **attrs: Any) -> _EpisodeArrays:
    """``episode`` as written to disk, with its reset seed and ``attrs`` as episode attributes."""
    return _EpisodeArrays(
        observations=stack_observations(episode.observations),
        actions=episode.actions,
        rewards=episode.rewards,
        terminations=episode.terminations,
        truncations=episode.truncations,
        infos=_info_arrays(episode.infos, info_keys),
        attrs={"seed": episode.seed, **attrs},
    )


def _summary(episode: Episode) -> dict[str, Any]:
    """What the collecting process's progress bar needs of a finished episode."""
    return {"steps": len(episode), "return": episode.total_reward, "success": episode.success}
