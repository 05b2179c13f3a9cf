"""What ``sb3_q2opt`` reads from an env besides its Gymnasium spaces: the env-to-algorithm protocol.

``sb3_q2opt`` imports no env package. An env (its *unwrapped* instance) may offer three optional
attributes, read through ``env.get_wrapper_attr`` (or ``VecEnv.get_attr`` on the first sub-env):

``binary_action_dims: tuple[int, ...]``
    Action dimensions that are on/off switches (``> 0`` is on; e.g. BinGrasp's gripper and
    terminate, ``(4, 5)``). CEM samples them as Bernoulli variables, random actions draw them
    with :data:`sb3_q2opt.exploration.RandomActions` probabilities. Without it every dimension
    is continuous.

``named_policies: Mapping[str, Callable[[env, int | None], predictor]]``
    Controllers that the env package knows for itself, by name: each value is called as
    ``factory(env, seed)`` with the user's env (the env, a wrapper or a VecEnv) and returns an
    object with SB3's ``predict``. ``Q2Opt(exploration_policy="scripted")`` (the default) and
    ``collect(policy="scripted" | "oracle")`` look names up here. BinGrasp-v1 offers
    ``"scripted"`` (the paper's exploration policy) and ``"oracle"`` (a privileged near-optimal
    controller).

``action_alternatives: Callable[[observation, action], array | None]``
    A rule that may replace an action the policy chose: called with one observation (not a
    batch) and that action (in the env's action space), it returns None (keep the action) or
    (K, A) actions, of which the one the acting critic scores highest is taken instead.
    ``Q2Opt(action_alternatives=True)`` acts with it (:meth:`Q2OptPolicy.predict
    <sb3_q2opt.policies.Q2OptPolicy.predict>`), in training and in ``predict``. BinGrasp-v1
    offers :func:`grasp_gym.envs.bin_grasp.close_in_place`: a close from an open gripper that
    also moves becomes the move alone or the close made in place (docs/results.md 1v, 1w).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["action_alternatives", "binary_action_dims", "named_policies", "make_named_policy"]


def _env_attr(env: Any, name: str) -> Any:
    """``name`` of the env behind ``env`` (env, wrapper or VecEnv), or None when it has none."""
    if hasattr(env, "get_attr") and hasattr(env, "num_envs"):  # an SB3 VecEnv
        # ask first: a SubprocVecEnv's worker dies on a get_attr of a missing attribute
        if not env.has_attr(name):
            return None
        return env.get_attr(name, indices=[0])[0]
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return None


def binary_action_dims(env: Any) -> tuple[int, ...]:
    """The env's ``binary_action_dims``; () when it has none.

    :param env: an env, a wrapper or a VecEnv
    """
    dims = _env_attr(env, "binary_action_dims")
    return () if dims is None else tuple(int(d) for d in dims)


def named_policies(env: Any) -> Mapping[str, Callable[..., Any]]:
    """The env's ``named_policies`` table; empty when it has none.

    :param env: an env, a wrapper or a VecEnv
    """
    table = _env_attr(env, "named_policies")
    return {} if table is None else dict(table)


def make_named_policy(env: Any, name: str, seed: int | None = None) -> Any:
    """Build the env's controller ``name`` for ``env``.

    :param env: an env, a wrapper or a VecEnv
    :param name: a key of the env's ``named_policies``
    :param seed: the controller's seed
    :return: an object with SB3's ``predict``
    :raises KeyError: the env offers no policy of that name (the message lists what it offers)
    """
    table = named_policies(env)
    if name not in table:
        env_id = getattr(getattr(env, "spec", None), "id", None) or type(env).__name__
        offered = ", ".join(sorted(table)) or "none"
        raise KeyError(
            f"env {env_id} offers no policy named {name!r} (its named_policies: {offered})"
        )
    return table[name](env, seed)


def action_alternatives(env: Any) -> Callable[[Any, Any], Any] | None:
    """The env's ``action_alternatives`` rule; None when it has none.

    :param env: an env, a wrapper or a VecEnv
    :raises ValueError: an attribute of that name that is not callable
    """
    rule = _env_attr(env, "action_alternatives")
    if rule is not None and not callable(rule):
        raise ValueError(f"the env's action_alternatives must be callable, got {rule!r}")
    return rule
