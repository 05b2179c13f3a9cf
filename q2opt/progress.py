"""Progress for output that is not a terminal: a plain line at an interval.

On a terminal the ``q2opt`` command shows tqdm/rich progress bars (SB3's ``progress_bar=True``);
in a log file or a pipe those print nothing useful (or one endless ``\\r`` line), so there it
prints a line like ``q2opt train: 500/3000 env steps (17%), 12.3 env steps/s, 25 episodes,
success 0.24, 7.1 steps/episode, 41 s`` every ``every`` units of work or ``every_s`` seconds,
whichever comes first.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["ProgressLine", "ProgressLogCallback"]


class ProgressLine:
    """Prints ``label: done/total unit (pct), rate, [episodes, success, length,] elapsed``
    when due.

    :param label: what is running, e.g. ``"q2opt train"``
    :param total: the amount of work of the whole run (None: unknown)
    :param unit: the unit of ``done``, e.g. ``"env steps"``
    :param every: print when this much work was done since the last line ...
    :param every_s: ... or this many seconds have passed since it (checked at each update)
    :param write: where the line goes (default: ``print`` with flush)
    :param clock: monotonic seconds (for tests)
    """

    def __init__(
        self,
        label: str,
        total: int | None,
        unit: str,
        *,
        every: int = 500,
        every_s: float = 30.0,
        write: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if every < 1 or not every_s > 0:
            raise ValueError(f"every must be >= 1 and every_s > 0, got {every!r}, {every_s!r}")
        self.label, self.total, self.unit = label, total, unit
        self.every, self.every_s = int(every), float(every_s)
        self._write = write if write is not None else _print
        self._clock = clock
        self._start = clock()
        self._last_done, self._last_time = 0, self._start

    def update(
        self,
        done: int,
        *,
        episodes: int | None = None,
        success: float | None = None,
        length: float | None = None,
        force: bool = False,
    ) -> bool:
        """Print a line if one is due (or ``force``) and work was done since the last one.

        :param done: work done so far (absolute, in ``unit``)
        :param episodes: episodes finished so far (None: not shown)
        :param success: a success rate to show (None: not shown)
        :param length: the mean length of the episodes behind ``success`` (None: not shown)
        :param force: print now (e.g. at the end), unless nothing was done since the last line
        :return: whether a line was printed
        """
        now = self._clock()
        due = done - self._last_done >= self.every or now - self._last_time >= self.every_s
        if done <= self._last_done or not (due or force):
            return False
        self._last_done, self._last_time = done, now
        self._write(self.format(done, now - self._start, episodes, success, length))
        return True

    def format(
        self,
        done: int,
        elapsed: float,
        episodes: int | None,
        success: float | None,
        length: float | None = None,
    ) -> str:
        """The line for ``done`` units after ``elapsed`` seconds."""
        of = "" if self.total is None else f"/{self.total}"
        pct = f" ({100.0 * done / self.total:.0f}%)" if self.total else ""
        parts = [f"{done}{of} {self.unit}{pct}", f"{done / max(elapsed, 1e-9):.1f} {self.unit}/s"]
        if episodes is not None:
            parts.append(f"{episodes} episodes")
        if success is not None:
            parts.append(f"success {success:.2f}")
        if length is not None:  # 0.00 over 1-step episodes (stopping at once) is not 0.00 over 20
            parts.append(f"{length:.1f} steps/episode")
        parts.append(f"{elapsed:.0f} s")
        return f"{self.label}: " + ", ".join(parts)


def _print(line: str) -> None:
    print(line, flush=True)


class ProgressLogCallback(BaseCallback):
    """SB3 callback: a :class:`ProgressLine` during ``learn`` (or ``learn_offline``).

    Online it counts env steps (``num_timesteps``), finished episodes and the success rate of
    the last ``window`` of them (``info["is_success"]``); offline (``count="calls"``) it counts
    ``on_step`` calls, which ``learn_offline`` makes once per gradient step. Beside the recent
    success it shows the mean length of the same episodes, where the env is wrapped in SB3's
    ``Monitor`` (``info["episode"]["l"]``; ``make_vec_env`` does it).

    :param total: the run's length (``total_timesteps`` or ``gradient_steps``)
    :param label: the line's label
    :param unit: the unit of ``total``
    :param count: ``"timesteps"`` (online) or ``"calls"`` (offline)
    :param every: see :class:`ProgressLine`
    :param every_s: see :class:`ProgressLine`
    :param window: episodes in the "recent success" rate
    :param write: where the lines go (default: ``print``)
    """

    def __init__(
        self,
        total: int,
        *,
        label: str = "q2opt train",
        unit: str = "env steps",
        count: str = "timesteps",
        every: int = 500,
        every_s: float = 30.0,
        window: int = 100,
        write: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__()
        if count not in ("timesteps", "calls"):
            raise ValueError(f"count must be 'timesteps' or 'calls', got {count!r}")
        self.count = count
        self.line = ProgressLine(label, total, unit, every=every, every_s=every_s, write=write)
        self.episodes = 0
        self.recent: deque[bool] = deque(maxlen=window)
        self.lengths: deque[int] = deque(maxlen=window)

    def _done(self) -> int:
        return self.num_timesteps if self.count == "timesteps" else self.n_calls

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        infos = self.locals.get("infos") or []
        if dones is not None:
            for done, info in zip(dones, infos, strict=False):
                if done:
                    self.episodes += 1
                    if "is_success" in info:
                        self.recent.append(bool(info["is_success"]))
                    if isinstance(info.get("episode"), dict) and "l" in info["episode"]:
                        self.lengths.append(int(info["episode"]["l"]))
        self._log(force=False)
        return True

    def _on_training_end(self) -> None:
        self._log(force=True)

    def _log(self, force: bool) -> None:
        online = self.count == "timesteps"
        success = sum(self.recent) / len(self.recent) if self.recent else None
        length = sum(self.lengths) / len(self.lengths) if self.lengths else None
        self.line.update(
            self._done(),
            episodes=self.episodes if online else None,
            success=success,
            length=length,
            force=force,
        )
