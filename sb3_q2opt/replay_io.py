"""Replay buffers saved without their empty rows, so a long run can stop and resume.

SB3's ``save_replay_buffer`` pickles the buffer object as it is: every preallocated row, filled
or not. A 100 000-transition buffer of BinGrasp's wrist observations (two 64×64 RGB images and
the state, for s and s') is ~4.9 GB on disk however few transitions it holds, and at 472×472 a
few hundred GB. :func:`compact` returns a shallow copy whose row arrays hold only the filled
rows; :func:`restore` pads a loaded copy back to its capacity. The file stays a pickle of the
same buffer class (``load_from_pkl`` reads it; :meth:`sb3_q2opt.Q2Opt.load_replay_buffer` pads it),
and an SB3 pickle of a whole buffer loads unchanged.

Which arrays are rows is read from the buffer itself: every numpy array (or dict of arrays, as
in ``DictReplayBuffer``) whose first dimension is ``buffer_size``, so subclasses with more
per-transition arrays (n-step buffers) are kept whole too.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

__all__ = ["compact", "filled_rows", "restore"]

# set on a compact copy: (the buffer_size to pad back to, the names of its row arrays)
_SAVED = "_q2opt_saved_rows"


def filled_rows(buffer: ReplayBuffer) -> int:
    """Rows that hold data: all when full; else ``pos``, plus one with
    ``optimize_memory_usage`` (the next observation of the last transition sits at ``pos``)."""
    if buffer.full:
        return buffer.buffer_size
    extra = 1 if getattr(buffer, "optimize_memory_usage", False) else 0
    return min(buffer.pos + extra, buffer.buffer_size)


def _row_arrays(buffer: ReplayBuffer) -> dict[str, Any]:
    rows = {}
    for name, value in vars(buffer).items():
        if isinstance(value, np.ndarray) and value.ndim and len(value) == buffer.buffer_size:
            rows[name] = value
        elif (
            isinstance(value, dict)
            and value
            and all(
                isinstance(v, np.ndarray) and v.ndim and len(v) == buffer.buffer_size
                for v in value.values()
            )
        ):
            rows[name] = value
    return rows


def compact(buffer: ReplayBuffer) -> ReplayBuffer:
    """A shallow copy of ``buffer`` whose row arrays are views of its filled rows (to pickle)."""
    n = filled_rows(buffer)
    out = copy.copy(buffer)
    rows = _row_arrays(buffer)
    for name, value in rows.items():
        if isinstance(value, dict):
            setattr(out, name, {k: v[:n] for k, v in value.items()})
        else:
            setattr(out, name, value[:n])
    setattr(out, _SAVED, (buffer.buffer_size, tuple(rows)))
    return out


def restore(buffer: ReplayBuffer) -> ReplayBuffer:
    """Pad the row arrays of a loaded :func:`compact` copy back to its capacity (in place); a
    buffer pickled whole is returned as it is."""
    saved = vars(buffer).pop(_SAVED, None)
    if saved is None:
        return buffer
    capacity, names = saved
    n = filled_rows(buffer)

    def pad(a: np.ndarray) -> np.ndarray:
        if len(a) != n:
            raise ValueError(
                f"saved replay buffer is inconsistent: an array holds {len(a)} rows, "
                f"its pos/full say {n}"
            )
        if n == capacity:
            return a
        full = np.zeros((capacity, *a.shape[1:]), dtype=a.dtype)
        full[:n] = a
        return full

    for name in names:
        value = getattr(buffer, name)
        if isinstance(value, dict):
            setattr(buffer, name, {k: pad(v) for k, v in value.items()})
        else:
            setattr(buffer, name, pad(value))
    return buffer
