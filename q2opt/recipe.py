"""What ``q2opt train`` uses when no flag says otherwise: the CPU recipe, per env.

``Q2Opt``'s own defaults are the recipe's generic part (:mod:`sb3_q2opt.presets`). What depends on
the env lives here, in the app layer that knows both packages: for BinGrasp, QT-Opt's
low-dimensional state with the image (``obs_mode="rgb_proprio"``, whose measured finger closure
tells a held object from an empty close). docs/results.md has the measurements behind each item.
"""

from __future__ import annotations

import argparse
import ast
from collections.abc import Iterable
from typing import Any

__all__ = ["env_recipe", "parse_settings", "positive_int"]

#: By env family (the id without its version): env kwargs, then Q2Opt settings.
_RECIPES: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "BinGrasp": ({"obs_mode": "rgb_proprio"}, {}),
}


def env_recipe(env_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(env kwargs, ``Q2Opt`` settings) of the recipe for ``env_id``; empty for other envs.

    :param env_id: a Gymnasium id, e.g. ``"BinGrasp-v1"`` or ``"grasp_gym:BinGrasp-v1"``
    """
    family = env_id.split(":")[-1].rsplit("-v", 1)[0]
    env_kwargs, settings = _RECIPES.get(family, ({}, {}))
    return dict(env_kwargs), dict(settings)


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
