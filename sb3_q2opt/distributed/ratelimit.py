"""Reverb's ``SampleToInsertRatio`` rule for replay (Cassirer et al. 2021, "Reverb: A Framework
for Experience Replay", section "Rate limiting"), counted in transitions.

With ``diff = inserted · samples_per_insert − sampled``, Reverb keeps ``diff`` inside
``[c − error_buffer, c + error_buffer]``, ``c = min_size_to_sample · samples_per_insert``:

- an insert may start while ``diff + samples_per_insert ≤ c + error_buffer`` (always while the
  replay holds fewer than ``min_size_to_sample`` transitions);
- a sample of ``n`` transitions may start once the replay holds ``min_size_to_sample`` and
  ``diff − n ≥ c − error_buffer``.

An insert here is a whole episode (up to ``max_insert`` transitions, admitted when its first
transition would be), a sample one batch (up to ``max_sample``). Neither can be blocked while the
other is too, as long as ``2 · error_buffer ≥ samples_per_insert + max_sample``; settings that
could deadlock are refused at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SampleToInsertRatio"]


@dataclass
class SampleToInsertRatio:
    """
    :param samples_per_insert: transitions sampled per transition inserted (single-process
        Q2Opt: ``batch_size · gradient_steps / train_freq``)
    :param min_size_to_sample: transitions in the replay before the first sample
    :param error_buffer: how far ``diff`` may stray from its centre (None: the smallest that
        cannot deadlock, plus one episode of slack)
    :param max_insert: the most transitions one insert carries (an episode's length)
    :param max_sample: the most transitions one sample takes (a batch)
    :raises ValueError: a non-positive ratio, size or count, or an ``error_buffer`` that can
        deadlock
    """

    samples_per_insert: float
    min_size_to_sample: int = 1
    error_buffer: float | None = None
    max_insert: int = 1
    max_sample: int = 1
    inserted: int = 0
    sampled: int = 0

    def __post_init__(self) -> None:
        spi = self.samples_per_insert
        if isinstance(spi, bool) or not isinstance(spi, int | float) or not spi > 0:
            raise ValueError(f"samples_per_insert must be a number > 0, got {spi!r}")
        if not math.isfinite(spi):
            raise ValueError(f"samples_per_insert must be finite, got {spi!r}")
        for name in ("min_size_to_sample", "max_insert", "max_sample"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        smallest = (spi + self.max_sample) / 2.0
        if self.error_buffer is None:
            self.error_buffer = smallest + self.max_insert * spi
        elif not self.error_buffer >= smallest:
            raise ValueError(
                f"error_buffer={self.error_buffer!r} can deadlock: with samples_per_insert={spi} "
                f"and batches of {self.max_sample} it must be >= {smallest:g} "
                "((samples_per_insert + max_sample) / 2)"
            )
        self.samples_per_insert = float(spi)
        self.error_buffer = float(self.error_buffer)

    @property
    def centre(self) -> float:
        return self.min_size_to_sample * self.samples_per_insert

    @property
    def diff(self) -> float:
        return self.inserted * self.samples_per_insert - self.sampled

    def can_insert(self) -> bool:
        """Whether an insert may start now."""
        if self.inserted < self.min_size_to_sample:
            return True
        return self.diff + self.samples_per_insert <= self.centre + self.error_buffer

    def can_sample(self, n: int) -> bool:
        """Whether a sample of ``n`` transitions may start now."""
        if self.inserted < self.min_size_to_sample:
            return False
        return self.diff - n >= self.centre - self.error_buffer

    def insert(self, n: int) -> None:
        """Count an insert of ``n`` transitions (call after :meth:`can_insert` said yes)."""
        self.inserted += int(n)

    def sample(self, n: int) -> None:
        """Count a sample of ``n`` transitions (call after :meth:`can_sample` said yes)."""
        self.sampled += int(n)

    def state(self) -> dict[str, int]:
        return {"inserted": self.inserted, "sampled": self.sampled}
