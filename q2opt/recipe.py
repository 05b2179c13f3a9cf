"""What ``q2opt train`` uses when no flag says otherwise: the CPU recipe, per env.

``Q2Opt``'s own defaults are the recipe's generic part (:mod:`sb3_q2opt.presets`). What depends on
the env lives here, in the app layer that knows both packages. For BinGrasp (docs/results.md,
1e-1g and 1l have the measurements; the 10k protocol there is this recipe):

- 64 px images (the env's own default is the paper's 472 px, whose replay of 100 000
  transitions would need ~62 GiB: ``--image-size`` picks another);
- the observation: the image, the gripper state with its measured finger closure, and a wrist
  camera (``obs_mode="rgb_wrist_proprio"``; the paper's over-the-shoulder view alone is
  ``--obs-mode rgb_proprio``): only the wrist view lets a critic tell a good close from the
  image (1c);
- a warm start, the paper's own real-world recipe: a dataset of 2000 scripted episodes with
  20% random steps, recorded once and reused, starts the replay, and the critic takes 1000
  offline gradient steps on it before the online phase, which then has no scripted hand-over
  (1e);
- after it, 20% of the episodes are still the teacher's, itself 20% random, and random actions
  terminate with probability 0.05 (not 0.5) so that exploration does not end half the episodes
  (issue 11, item 3);
- QT-Opt learns at Adam 3e-4, not ``Q2Opt``'s 1e-3 (:attr:`Recipe.variant_settings`): at 1e-3
  its critic's mean Q falls after the warm start on some seeds, which then grip off-centre or
  close on nothing; at 3e-4 it grasps 0.59 ± 0.10 at 10 000 env steps over five seeds against
  0.40 ± 0.13, each seed better (1ag). The quantile critics do not gain from it (Q2F-Opt: 0.50
  and 0.43 against 0.46 and 0.62) and keep 1e-3;
- in runs long enough to level off, the final policy is a snapshot ensemble
  (:class:`Snapshot`): a checkpoint every tenth of the run (at most every 5000 env steps), and
  those from a fifth of the run on, and from 10 000 env steps on, acting as one model
  (``ensemble.zip``; the last model alone stays ``model.zip``). At 50 000 env steps it grasps
  0.70-0.73 on four runs where their last models grasp 0.47-0.64 (1ab, 1ad, 1ae). Shorter runs
  (under 15 000 env steps) keep their last model.

At 10 000 online steps, over seeds 0-4, this recipe grasps 0.55 ± 0.10 of the unseen objects
with Q2F-Opt, 0.45 ± 0.13 with Q2R-Opt and 0.59 ± 0.10 with QT-Opt (at its 3e-4), against the
scripted teacher's 0.38 ± 0.05 (docs/reproduction.md, experiment 1; QT-Opt: 1ag).
``--preset paper`` is the paper's: its settings, its observation, no warm start.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from sb3_q2opt import datasets

__all__ = ["Recipe", "Snapshot", "WarmStart", "env_recipe", "parse_settings", "positive_int"]


@dataclass(frozen=True)
class WarmStart:
    """A dataset of the env's own ``policy`` (one of its ``named_policies``) that starts the
    replay, recorded on first use under an id that names what it holds, then reused.

    :param episodes: episodes recorded (``--pretrain-episodes``)
    :param epsilon: share of the policy's steps replaced by uniformly random ones
    :param gradient_steps: offline gradient steps on it before the online phase
    :param settings: ``Q2Opt`` settings that hold only with the warm start (no scripted hand-over
        after one)
    :param policy: the env's named policy that records it
    :param seed: the recording's seed, fixed: every training seed starts from the same data
    :param random_binary_probs: on-probabilities of the binary dimensions in its random steps
        (``collect``'s; None: uniform, BinGrasp's terminate half the time)
    """

    episodes: int
    epsilon: float
    gradient_steps: int
    settings: Mapping[str, Any] = field(default_factory=dict)
    policy: str = "scripted"
    seed: int = 0
    random_binary_probs: tuple[float, ...] | None = None

    def dataset_id(self, env_id: str, env_kwargs: Mapping[str, Any]) -> str:
        """The Minari id of its dataset for this env: readable, and a hash of everything the
        episodes depend on (another image size, split or camera is another dataset)."""
        bare = _bare_id(env_id)
        what = [bare, dict(env_kwargs), self.policy, self.epsilon, self.episodes, self.seed]
        tag = ""
        if self.random_binary_probs is not None:  # absent from the hash when unset: ids stay
            what.append([float(p) for p in self.random_binary_probs])
            tag = "_rb" + "-".join(f"{round(100 * p)}" for p in self.random_binary_probs)
        digest = hashlib.sha1(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()
        size = env_kwargs.get("image_size")
        parts = [
            bare.rsplit("-v", 1)[0].lower(),
            env_kwargs.get("obs_mode"),
            f"{size}px" if size else None,
            f"{self.policy}{self.episodes}_eps{round(100 * self.epsilon)}{tag}_s{self.seed}",
            digest[:8],
        ]
        name = "_".join(str(p) for p in parts if p)
        return f"q2opt-recipe/{name}-v0"

    def load(self, dataset_id: str, data_path: str | os.PathLike | None = None) -> Any:
        """Its dataset if an earlier run recorded it whole, else None.

        :raises DatasetError: it is there with fewer episodes (an interrupted recording)
        """
        try:
            dataset = datasets.load(dataset_id, data_path=data_path)
        except datasets.DatasetError:
            return None
        if dataset.total_episodes != self.episodes:
            raise datasets.DatasetError(
                f"the recipe's dataset {dataset_id} has {dataset.total_episodes} of "
                f"{self.episodes} episodes (an interrupted recording?): delete it "
                f"(minari delete {dataset_id}) to record it again, or pass it as --pretrain "
                "to use it as it is"
            )
        return dataset

    def record(
        self,
        env_id: str,
        env_kwargs: Mapping[str, Any],
        dataset_id: str,
        workers: int = 1,
        data_path: str | os.PathLike | None = None,
        progress_bar: bool = False,
        on_episode: Callable[[dict[str, Any]], None] | None = None,
    ) -> Any:
        """Record its dataset (:func:`sb3_q2opt.datasets.collect`: the same episodes with any
        number of workers; every finished one kept on Ctrl-C)."""
        return datasets.collect(
            env_id,
            env_kwargs=dict(env_kwargs),
            policy=self.policy,
            epsilon=self.epsilon,
            random_binary_probs=self.random_binary_probs,
            episodes=self.episodes,
            dataset_id=dataset_id,
            workers=workers,
            seed=self.seed,
            data_path=data_path,
            progress_bar=progress_bar,
            on_episode=on_episode,
            description="the q2opt recipe's warm start (q2opt/recipe.py)",
        )


@dataclass(frozen=True)
class Snapshot:
    """The final policy as a *snapshot ensemble*: the run's checkpoints from where its models
    have levelled off, acting as one model on their mean score
    (:func:`sb3_q2opt.ensemble.ensemble_of`).

    Snapshot ensembles are Huang et al.'s (ICLR 2017, "Snapshot Ensembles: Train 1, Get M for
    Free"). On BinGrasp at 50 000 env steps the single models of a run level off from ~10 000 on
    at 0.5-0.6 and scatter by ±0.05 from one checkpoint to the next, while their nine
    checkpoints from 10 000 on, every 5000, grasp 0.70-0.73 of the unseen objects together on
    four runs (docs/results.md 1ab, 1ad, 1ae). Before a run levels off its early checkpoints
    pull the ensemble down: in the 1000-step main job the ensemble from 200 steps on grasps less
    than the last model alone.

    :param checkpoints: checkpoints per run: one every ``timesteps // checkpoints`` env steps ...
    :param min_freq: ... but not more often than every ``min_freq``
    :param start: share of the run before which checkpoints stay out ...
    :param min_start: ... and env steps before which they stay out, however long the run; the
        first member is the first checkpoint at or after both
    """

    checkpoints: int = 10
    min_freq: int = 5000
    start: float = 0.2
    min_start: int = 10_000

    def checkpoint_freq(self, timesteps: int) -> int:
        """Env steps between checkpoints for a run of ``timesteps``."""
        return max(self.min_freq, timesteps // self.checkpoints)

    def first(self, timesteps: int, freq: int) -> int:
        """The env steps of the ensemble's first checkpoint, for checkpoints every ``freq``."""
        return freq * max(1, math.ceil(max(self.min_start, timesteps * self.start) / freq))


@dataclass(frozen=True)
class Recipe:
    """env kwargs, ``Q2Opt`` settings, an optional warm start and an optional snapshot
    ensemble as the final policy.

    :param variant_settings: per variant name, ``Q2Opt`` settings over ``settings``, the warm
        start's and the preset's (``--set`` still overrides them)
    """

    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    warm_start: WarmStart | None = None
    snapshot: Snapshot | None = None
    variant_settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


#: By env id and preset.
_RECIPES: Mapping[str, Mapping[str, Recipe]] = MappingProxyType(
    {
        "BinGrasp-v1": {
            "cpu": Recipe(
                env_kwargs={"obs_mode": "rgb_wrist_proprio", "image_size": 64},
                settings={
                    "random_binary_probs": (0.5, 0.05),
                    "exploration_epsilon": 0.2,
                    "exploration_mix": 0.2,
                },
                warm_start=WarmStart(
                    episodes=2000,
                    epsilon=0.2,
                    gradient_steps=1000,
                    settings={"exploration_steps": 0, "learning_starts": 0},
                ),
                snapshot=Snapshot(),
                variant_settings={"qtopt": {"learning_rate": 3e-4}},  # docs/results.md 1ag
            ),
            # the paper's state: the over-the-shoulder image, gripper status and height
            "paper": Recipe(env_kwargs={"obs_mode": "rgb_proprio"}),
        },
        # v0 has no wrist camera: the recipe before the warm start (docs/results.md 1a)
        "BinGrasp-v0": {
            "cpu": Recipe(env_kwargs={"obs_mode": "rgb_proprio", "image_size": 64}),
            "paper": Recipe(env_kwargs={"obs_mode": "rgb_proprio"}),
        },
    }
)


def _bare_id(env_id: str) -> str:
    """``"grasp_gym:BinGrasp-v1"`` -> ``"BinGrasp-v1"`` (the id without its module)."""
    return env_id.split(":")[-1]


def env_recipe(env_id: str, preset: str = "cpu") -> Recipe:
    """The recipe for ``env_id`` under ``preset`` (``"cpu"`` or ``"paper"``); empty for other envs.

    :param env_id: a Gymnasium id, e.g. ``"BinGrasp-v1"`` or ``"grasp_gym:BinGrasp-v1"``
        (``"BinGrasp-v0"``, which has no wrist camera, gets the over-the-shoulder view and no
        warm start)
    :param preset: a name of :data:`sb3_q2opt.presets.PRESETS`
    """
    return _RECIPES.get(_bare_id(env_id), {}).get(preset, Recipe())


def parse_settings(pairs: Iterable[str]) -> dict[str, Any]:
    """``["kappa=1.0", "random_binary_probs=(0.5, 0.05)", "policy_tau_sampling=uniform"]`` as a
    dict of ``Q2Opt`` settings: each value a Python literal, else the text itself.

    :param pairs: ``KEY=VALUE`` strings
    :raises ValueError: a pair without ``=``
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"settings are KEY=VALUE, got {pair!r}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer >= 1 (counts, steps, sizes), else one line that says so."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value
