"""Spaces in small pickles, for actor constructor arguments.

A ``Box`` pickles its bounds as full arrays: a 472×472×3 image space is two 668 kB arrays. Ray
puts any task or constructor argument above 100 kB into the object store, and an actor that
may restart then depends on that object outliving every restart (ray-project/ray#53727; Ray
logs an error for each such actor). :func:`small` wraps the spaces in a value so that each
pickles as a description (a Box whose bounds are one value each, as an image's 0 and 255, is
its shape, dtype and two numbers) and unpickles as an equal space, so that the constructor
arguments stay a few kB at any image size.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

__all__ = ["describe_space", "rebuild_space", "small"]


def describe_space(space: spaces.Space) -> tuple:
    """A small, picklable description of ``space`` (:func:`rebuild_space` inverts it)."""
    if type(space) is spaces.Box:
        low, high = space.low, space.high
        if low.size and (low == low.flat[0]).all() and (high == high.flat[0]).all():
            return ("box", space.shape, space.dtype.str, low.flat[0].item(), high.flat[0].item())
    if type(space) is spaces.Dict:
        return ("dict", [(key, describe_space(sub)) for key, sub in space.spaces.items()])
    if type(space) is spaces.Tuple:
        return ("tuple", [describe_space(sub) for sub in space.spaces])
    return ("space", space)  # anything else travels as it is (small, or not uniform)


def rebuild_space(description: tuple) -> spaces.Space:
    """The space of :func:`describe_space` (equal to the one described)."""
    kind, *rest = description
    if kind == "box":
        shape, dtype, low, high = rest
        return spaces.Box(low, high, shape, np.dtype(dtype))
    if kind == "dict":
        return spaces.Dict({key: rebuild_space(sub) for key, sub in rest[0]})
    if kind == "tuple":
        return spaces.Tuple([rebuild_space(sub) for sub in rest[0]])
    return rest[0]


class _Small:
    """Pickles as the description of its space; unpickles as the space itself."""

    def __init__(self, space: spaces.Space) -> None:
        self.space = space

    def __reduce__(self) -> tuple:
        return (rebuild_space, (describe_space(self.space),))


def small(value: Any) -> Any:
    """``value`` with every space in it (through dicts, lists and tuples) pickling small; what
    unpickles is ``value`` again."""
    if isinstance(value, spaces.Space):
        return _Small(value)
    if isinstance(value, dict):
        return {key: small(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(small(item) for item in value)
    return value
