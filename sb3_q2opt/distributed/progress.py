"""Live progress of a distributed run: a progress bar (tqdm's rich bar, as SB3's
``learn(progress_bar=True)`` shows) and/or a plain line at an interval for output that is not a
terminal. Both show what the SB3 logger gets at each ``log_interval``: env steps/s, gradient
steps/s, the achieved samples per insert, how far the collectors' and updaters' weights lag
behind the newest, and restarts.

A line reads::

    DistributedQ2Opt: 500/3000 env steps (17%), 12.3 env steps/s, 9.8 gradient steps/s,
    samples/insert 63.2, weights lag collectors 1 updaters 0.5, restarts 0, 25 episodes,
    success 0.24, 41 s

and the bar's description, shorter (its own rate column shows the env steps/s), ``9.8 grad/s
· spi 63.2 · lag 1/0.5 · restarts 0`` (lag: collectors/updaters); the whole bar wants a
terminal of ~110 columns (rich narrows its columns on a smaller one).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from typing import Any

__all__ = ["RunProgress", "describe", "describe_short"]

#: seconds between refreshes of the bar's numbers (each costs the driver a replay round trip)
BAR_REFRESH_S = 1.0


def _number(value: float) -> str:
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}"


def describe(values: dict[str, Any]) -> list[str]:
    """The run's numbers as a line's parts, in a fixed order; those absent from ``values`` are
    left out (e.g. env steps/s offline, a lag before any weights were used).

    :param values: a snapshot of the run (keys as the SB3 logger's ``distributed/...`` ones)
    """
    parts: list[str] = []
    if "env_steps_per_s" in values:
        parts.append(f"{values['env_steps_per_s']:.1f} env steps/s")
    if "gradient_steps_per_s" in values:
        parts.append(f"{values['gradient_steps_per_s']:.1f} gradient steps/s")
    if "samples_per_insert" in values:
        parts.append(f"samples/insert {values['samples_per_insert']:.1f}")
    lags = [
        f"{who} {_number(values[key])}"
        for who, key in (
            ("collectors", "collector_weights_lag"),
            ("updaters", "updater_weights_lag"),
        )
        if key in values
    ]
    if lags:
        parts.append("weights lag " + " ".join(lags))
    parts.append(f"restarts {values.get('restarts', 0)}")
    if values.get("episodes") is not None:
        parts.append(f"{values['episodes']} episodes")
    if values.get("success_rate") is not None:
        parts.append(f"success {values['success_rate']:.2f}")
    return parts


def describe_short(values: dict[str, Any]) -> str:
    """The same numbers for the bar's description (see the module docstring; the bar's own
    rate column shows the steps/s of its unit)."""
    parts: list[str] = []
    if "gradient_steps_per_s" in values and "env_steps_per_s" in values:
        parts.append(f"{values['gradient_steps_per_s']:.1f} grad/s")
    if "samples_per_insert" in values:
        parts.append(f"spi {values['samples_per_insert']:.1f}")
    lags = [
        _number(values[key]) if key in values else "-"
        for key in ("collector_weights_lag", "updater_weights_lag")
    ]
    if lags != ["-", "-"]:
        parts.append("lag " + "/".join(lags))
    parts.append(f"restarts {values.get('restarts', 0)}")
    return " · ".join(parts)


def _bar(total: int, unit: str) -> Any:
    """tqdm's rich bar, laid out as SB3's ``learn(progress_bar=True)`` shows it."""
    try:
        from tqdm import TqdmExperimentalWarning
        from tqdm.rich import tqdm
    except ImportError as err:  # pragma: no cover - the message is the point
        raise ImportError(
            "the progress bar needs tqdm and rich: pip install tqdm rich (or turn it off)"
        ) from err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TqdmExperimentalWarning)
        # "env steps" -> "step": the bar's own rate column reads "12.3 step/s"
        return tqdm(total=total, unit=unit.split()[-1].rstrip("s"))


class RunProgress:
    """
    :param total: the run's length in ``unit``
    :param unit: "env steps" (online) or "gradient steps" (offline)
    :param bar: show a progress bar (tqdm.rich)
    :param write: where progress lines go (None: no lines), e.g. ``print``
    :param every_s: seconds between lines (and a last line at :meth:`close`)
    :param label: the lines' first word
    :param clock: monotonic seconds (for tests)
    """

    def __init__(
        self,
        total: int,
        unit: str = "env steps",
        *,
        bar: bool = False,
        write: Callable[[str], None] | None = None,
        every_s: float = 30.0,
        label: str = "DistributedQ2Opt",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not every_s > 0:
            raise ValueError(f"every_s must be > 0 seconds, got {every_s!r}")
        self.total, self.unit, self.label = int(total), unit, label
        self.write, self.every_s, self.clock = write, float(every_s), clock
        self.start = clock()
        self.last_line = self.last_bar = self.start
        self.done = 0
        self.values: dict[str, Any] = {}
        self.bar = _bar(self.total, unit) if bar else None

    @property
    def active(self) -> bool:
        return self.bar is not None or self.write is not None

    def due(self) -> bool:
        """Whether new numbers would be shown now (the caller then fetches them)."""
        now = self.clock()
        bar_due = self.bar is not None and now - self.last_bar >= BAR_REFRESH_S
        line_due = self.write is not None and now - self.last_line >= self.every_s
        return bar_due or line_due

    def advance(self, done: int) -> None:
        """Move the bar to ``done`` (cheap: no new numbers)."""
        if self.bar is not None and done > self.bar.n:
            self.bar.update(min(done, self.total) - self.bar.n)
        self.done = max(self.done, int(done))

    def update(self, done: int, values: dict[str, Any], force: bool = False) -> None:
        """Show ``values`` (a snapshot of the run) at ``done``: on the bar, and as a line if one
        is due (or ``force``)."""
        self.advance(done)
        self.values = values
        now = self.clock()
        if self.bar is not None:
            self.bar.set_description_str(describe_short(values) + " ", refresh=False)
            self.last_bar = now
        if self.write is not None and (force or now - self.last_line >= self.every_s):
            self.write(self.line(now - self.start))
            self.last_line = now

    def line(self, elapsed: float) -> str:
        pct = f" ({100.0 * self.done / self.total:.0f}%)" if self.total else ""
        head = f"{self.done}/{self.total} {self.unit}{pct}"
        return f"{self.label}: " + ", ".join([head, *describe(self.values), f"{elapsed:.0f} s"])

    def close(self, values: dict[str, Any] | None = None, done: int | None = None) -> None:
        """The last numbers (a last line) at ``done`` (None: where it stands), the bar closed."""
        if values is not None:
            self.update(self.done if done is None else done, values, force=True)
        if self.bar is not None:
            self.bar.refresh()
            self.bar.close()
            self.bar = None
