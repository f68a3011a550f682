"""Progress of a run: a bar over flights and one bar per running flight, with ETAs."""

from __future__ import annotations

import sys
from collections.abc import Callable

from gravfg.runs.executors import Task


class FlightBars:
    """The flights bar and, while they run, one bar per flight over its simulated time."""

    def __init__(
        self, enabled: bool, total: int, initial: int, stages: list[str], duration_s: float
    ) -> None:
        self.enabled = enabled
        self.main = None
        self.slots: dict[Task, object] = {}
        self.stages = list(stages)
        self.duration = float(duration_s) if enabled else 0.0
        self.finished: set[Task] = set()
        if enabled:
            from tqdm import tqdm

            self._tqdm = tqdm
            self.main = tqdm(
                total=total, initial=initial, unit="flight", desc="flights", dynamic_ncols=True
            )

    def flight(self, task: Task, stage: str, t_s: float) -> None:
        """Move ``task``'s bar to simulated time ``t_s`` (s) of ``stage``."""
        if not self.enabled or task in self.finished:  # a heartbeat late for its flight
            return
        bar = self.slots.get(task)
        if bar is None:
            used = {b.pos for b in self.slots.values()}
            pos = next(k for k in range(1, len(self.slots) + 2) if k not in used)
            bar = self._tqdm(
                total=len(self.stages) * self.duration,
                desc=f"flight {task.index}",
                unit="s sim",
                unit_scale=True,
                position=pos,
                leave=False,
                dynamic_ncols=True,
                bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            )
            bar.pos = pos
            self.slots[task] = bar
        if stage == "done":
            n = bar.total
        else:
            k = self.stages.index(stage) if stage in self.stages else 0
            n = k * self.duration + min(t_s, self.duration)
        bar.n = n
        bar.set_description_str(
            f"flight {task.index}: {stage} {t_s:,.0f}/{self.duration:,.0f} s simulated"
        )

    def done(self, task: Task) -> None:
        """Close ``task``'s bar and advance the flights bar."""
        if not self.enabled:
            return
        self.finished.add(task)
        bar = self.slots.pop(task, None)
        if bar is not None:
            bar.close()
        self.main.update(1)

    def write(self, msg: str, log: Callable[[str], None]) -> None:
        """Log ``msg`` without breaking the bars."""
        if self.enabled:  # clear the bars, write, redraw them
            with self._tqdm.external_write_mode(file=sys.stderr):
                log(msg)
        else:
            log(msg)

    def close(self) -> None:
        """Close every bar."""
        for bar in self.slots.values():
            bar.close()
        self.slots.clear()
        if self.main is not None:
            self.main.close()


def fmt_eta(seconds: float) -> str:
    """``H:MM:SS`` (or ``M:SS``) of a duration in seconds."""
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"
