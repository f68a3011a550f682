"""Progress of a run: a bar over flights and one bar per running flight, with ETAs.

A flight's bar is weighted by the wall time of its stages, not their simulated time.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from gravfg.runs.executors import Task

#: Wall time of each stage per simulated hour, s: medians of the README's first command's
#: flights (2 workers side by side on 2 cores, the paper's full flight, 3.16 h; the MPF's from
#: the per-flight cost benchmark), the weights of a run's first flights' bars until one of its
#: own flights has finished and measured them.
STAGE_COST_S_PER_H = {"sensors": 0.5, "ins": 0.15, "ellipse_fit": 0.05, "pf": 1.2, "mpf": 2.0,
                      "isam2": 4.4, "batch": 1.4}  # fmt: skip
#: The passes of the estimators that report them (``stage:phase``), in their order, with each
#: one's share of its stage's first-flight weight (the same flights' profile: the PF estimator
#: runs the filter the smoothers' priors come from, iSAM2 fits its clouds and builds the IMU
#: chain, the batch then reuses both).
PHASES = {"isam2": ("PF", "chain", "solve"), "batch": ("PF", "chain", "solve")}
PHASE_SHARE = {"isam2": {"PF": 0.05, "chain": 0.2, "solve": 0.75},
               "batch": {"PF": 0.0, "chain": 0.0, "solve": 1.0}}  # fmt: skip


class FlightBars:
    """The flights bar and, while they run, one bar per flight, weighted by each stage's cost.

    A flight's bar runs over the stages (and the smoothers' passes, :data:`PHASES`) in order,
    each weighted by its expected wall time: the mean measured on this run's finished flights,
    or :data:`STAGE_COST_S_PER_H` before the first has finished. Within a pass the bar moves
    with the simulated time the pass reports, so its ETA is the wall time left, not the
    simulated time left over a rate averaged across stages of very different costs (a PF
    second costs a fifth of an online smoother's).
    """

    def __init__(
        self, enabled: bool, total: int, initial: int, stages: list[str], duration_s: float
    ) -> None:
        self.enabled = enabled
        self.main = None
        self.slots: dict[Task, object] = {}
        self.stages = list(stages)
        self.units = [(st, ph) for st in self.stages for ph in PHASES.get(st, (None,))]
        self.duration = float(duration_s) if enabled else 0.0
        self.finished: set[Task] = set()
        self.measured: dict[tuple, list[float]] = {}  #: unit -> wall s per finished flight
        self._current: dict[Task, tuple] = {}  #: task -> (unit, its start, wall per unit)
        if enabled:
            from tqdm import tqdm

            self._tqdm = tqdm
            self.main = tqdm(
                total=total, initial=initial, unit="flight", desc="flights", dynamic_ncols=True
            )

    def expected(self, unit: tuple) -> float:
        """Expected wall time of a stage's pass in one flight, s."""
        got = self.measured.get(unit)
        if got:
            return sum(got) / len(got)
        stage, phase = unit
        w = STAGE_COST_S_PER_H.get(stage, 1.0) * self.duration / 3600.0
        return w * (PHASE_SHARE.get(stage, {}).get(phase, 1.0) if phase else 1.0)

    def _unit(self, stage: str) -> tuple | None:
        base, _, phase = stage.partition(":")
        if base not in self.stages:
            return None
        phases = PHASES.get(base, (None,))
        if phase and phase in phases:
            return (base, phase)
        return (base, phases[0])

    def _clock(self, task: Task, unit: tuple) -> None:
        """Time the passes of ``task``: the wall time of the one before ``unit`` ends now."""
        now = time.perf_counter()
        cur = self._current.get(task)
        if cur is None:
            self._current[task] = (unit, now, {})
            return
        last, t0, walls = cur
        if unit != last:
            walls[last] = walls.get(last, 0.0) + now - t0
            self._current[task] = (unit, now, walls)

    def flight(self, task: Task, stage: str, t_s: float) -> None:
        """Move ``task``'s bar to simulated time ``t_s`` (s) of ``stage`` (``stage:phase``)."""
        if not self.enabled or task in self.finished:  # a heartbeat late for its flight
            return
        unit = None if stage == "done" else self._unit(stage)
        if unit is not None:
            self._clock(task, unit)
        bar = self.slots.get(task)
        if bar is None:
            used = {b.pos for b in self.slots.values()}
            pos = next(k for k in range(1, len(self.slots) + 2) if k not in used)
            bar = self._tqdm(
                total=round(sum(self.expected(u) for u in self.units), 3),
                desc=f"flight {task.index}",
                unit="s",
                position=pos,
                leave=False,
                dynamic_ncols=True,
                bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            )
            bar.pos = pos
            self.slots[task] = bar
        if stage == "done":
            n = bar.total
        elif unit is None:
            n = bar.n
        else:
            i = self.units.index(unit)
            frac = min(max(t_s, 0.0) / self.duration, 1.0) if self.duration > 0 else 0.0
            n = sum(self.expected(u) for u in self.units[:i]) + frac * self.expected(unit)
        bar.n = min(n, bar.total)
        label = stage if unit is None or unit[1] is None else f"{unit[0]} ({unit[1]})"
        bar.set_description_str(
            f"flight {task.index}: {label} {t_s:,.0f}/{self.duration:,.0f} s simulated"
        )

    def done(self, task: Task) -> None:
        """Close ``task``'s bar and advance the flights bar."""
        if not self.enabled:
            return
        self.finished.add(task)
        cur = self._current.pop(task, None)
        if cur is not None:  # this flight's wall time per pass: the next flights' weights
            last, t0, walls = cur
            walls[last] = walls.get(last, 0.0) + time.perf_counter() - t0
            for u in self.units:
                self.measured.setdefault(u, []).append(walls.get(u, 0.0))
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
