"""SB3 callbacks in the distributed drivers: called once per env step, as with one env."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.type_aliases import MaybeCallback

__all__ = ["as_callback", "step_callbacks"]


def step_callbacks(
    cb: BaseCallback, model: Any, counted: int, now: int, successes: list[bool | None]
) -> tuple[int, bool]:
    """Call ``cb.on_step()`` once per env step from ``counted`` to ``now`` (as SB3 does with one
    env), the model's ``num_timesteps`` moving along; the last call sees the finished episodes
    in ``locals["dones"]`` / ``locals["infos"]``.

    :return: the steps counted, and False if a callback asked to stop
    """
    while counted < now:
        counted += 1
        model.num_timesteps = counted
        if counted == now and successes:
            infos = [{} if s is None else {"is_success": bool(s)} for s in successes]
            cb.update_locals({"dones": [True] * len(successes), "infos": infos})
        else:
            cb.update_locals({"dones": None, "infos": None})
        if not cb.on_step():
            return counted, False
    return counted, True


def as_callback(callback: MaybeCallback, model: Any) -> BaseCallback:
    if isinstance(callback, list):
        callback = CallbackList(callback)
    elif callback is None:
        callback = CallbackList([])
    elif not isinstance(callback, BaseCallback):
        callback = ConvertCallback(callback)
    callback.init_callback(model)
    return callback
