"""The chunked driver of a run: progress, thread choice, checkpoints on a timer and on a
signal, divergence checks and the observer, for any integrator with the protocol

    integ.start(v0) -> (state, record of t = 0)
    integ.advance(state, n_steps, sample_every, snap_step) -> (records of the sampled
        steps in (step, step + n_steps], index of the first, (q, v) at snap_step or None)

(``simulation.Integrator``, ``implicit.CrankNicolson``, ``rotations.FrictionalIntegrator``).
``drive`` advances one state to its last step; the caller builds the state (``start`` or
a checkpoint) and writes the run file. Results do not depend on how the steps are cut into
chunks, nor on the thread count (the kernels sum in a fixed order).
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba
import numpy as np

from granular_sound.dynamics import kernels
from granular_sound.errors import IntegrationDiverged

if TYPE_CHECKING:
    from granular_sound.operators.contact_operator import ContactOperator


# ------------------------------------------------------------------ progress
class _Progress:
    def __init__(self, enabled: bool, total: int, label: str):
        self.bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("steps"), TimeElapsedColumn(), TextColumn("ETA"),
                            TimeRemainingColumn(), console=Console(stderr=True))
        self.bar.start()
        self.task = self.bar.add_task(label, total=total)

    def update(self, completed: int) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=completed)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


# ------------------------------------------------------------------ threads
class _Threads:
    """One numba thread or all of them for a run's kernels, whichever is faster now.

    On a dedicated machine all threads win from N ~ 8192 on (``kernels.use_parallel``); on
    a shared, loaded one every parallel region can wait for a descheduled thread, and one
    thread is several times faster (N = 2^16 on 2 cores at load 9: 5 against 19-23 ms per
    step, the Lanczos estimate 1.1 against 4.5-6 s). So the choice is timed: once for the
    products of the spectral estimate (``lanczos``), then while the steps run, as FIRE's
    engine does (``jamming.fire._Engine``): timed chunks of each kind first, then a probe of
    the other kind now and then, the interval doubling each time the probe loses. One
    thread must be ``SERIAL_MARGIN`` cheaper to be kept. The kernels add their partial sums
    in a fixed chunk order, so every record is bitwise the same whatever the choice.
    """

    PROBE_S = 0.25  # seconds of a timed probe chunk
    SETTLE = 8  # untimed steps after a switch (the arrays move between the cores' caches)
    PROBE_EVERY_S = 15.0
    PROBE_EVERY_MAX_S = 240.0
    SERIAL_MARGIN = 0.9

    def __init__(self, auto: bool):
        self.all = numba.get_num_threads()
        self.auto = bool(auto) and self.all > 1
        self.mode = 1  # 1: all threads, 0: one
        self.cost: list[float | None] = [None, None]  # seconds per step, per mode
        self.phase = "warm"  # warm / settle (untimed), probe, run (timed)
        self.after_settle = "probe"
        self.interval = self.PROBE_EVERY_S
        self.next_probe = math.inf

    def _use(self, mode: int) -> None:
        self.mode = mode
        numba.set_num_threads(self.all if mode else 1)

    def restore(self) -> None:
        if self.auto:
            numba.set_num_threads(self.all)

    @contextlib.contextmanager
    def lanczos(self, be, op: ContactOperator):
        """Run the block inside (the spectral estimate) on the kind that does its products
        (one force and two dots, the work of one Lanczos step) faster."""
        try:
            if self.auto:
                data = be.prepare(op, np.zeros((op.n, 2)))
                x = np.ones((op.n, 2, 1))
                best = [math.inf, math.inf]
                for mode in (1, 0):
                    self._use(mode)
                    for call in range(3):  # the first call may load the kernels
                        t0 = time.perf_counter()
                        be.dot(be.force(data, 0.0, x, x), x)
                        be.dot(x, x)
                        if call:
                            best[mode] = min(best[mode], time.perf_counter() - t0)
                self._use(0 if best[0] <= self.SERIAL_MARGIN * best[1] else 1)
            yield
        finally:
            self.restore()

    def chunk(self, n: int) -> tuple[int, bool]:
        """Steps of the next chunk (at most ``n``) and whether to time it; sets the threads."""
        if not self.auto:
            return n, False
        if self.phase == "run" and time.perf_counter() >= self.next_probe:
            self._switch(1 - self.mode, "probe")
        self._use(self.mode)
        if self.phase == "warm":  # the first chunk builds the half list and loads kernels
            return min(n, 16), False
        if self.phase == "settle":
            return min(n, self.SETTLE), False
        if self.phase == "probe":
            c = self.cost[self.mode] or self.cost[1 - self.mode]
            return (min(n, max(16, int(self.PROBE_S / c))) if c else n), True
        return n, True

    def measured(self, per_step: float, timed: bool) -> None:
        """Account for a chunk of ``chunk``: ``per_step`` its wall seconds per step."""
        if not self.auto:
            return
        if not timed:
            self.phase = "probe" if self.phase == "warm" else self.after_settle
            return
        old = self.cost[self.mode]
        if self.phase != "probe":  # a running mean over the chunks of the chosen kind
            self.cost[self.mode] = per_step if old is None else 0.5 * (old + per_step)
            return
        self.cost[self.mode] = per_step  # a probe replaces what may be minutes old
        if self.cost[1 - self.mode] is None:
            self._switch(1 - self.mode, "probe")
            return
        best = 0 if self.cost[0] <= self.SERIAL_MARGIN * self.cost[1] else 1
        lost = best != self.mode
        periodic = math.isfinite(self.next_probe)
        self.interval = (min(2.0 * self.interval, self.PROBE_EVERY_MAX_S) if lost and periodic
                         else self.PROBE_EVERY_S)
        self.next_probe = time.perf_counter() + self.interval
        if lost:
            self._switch(best, "run")
        else:
            self.phase = "run"

    def _switch(self, mode: int, then: str) -> None:
        self.mode = mode
        self.phase = "settle"
        self.after_settle = then


# ------------------------------------------------------------------ the loop
@dataclass
class RunBuffers:
    """What a run accumulates: ``records`` [n_records, fields, nb] (the first ``n_done``
    written) and the velocity snapshots [(step, q, v)]."""

    records: np.ndarray
    n_done: int
    snapshots: list = field(default_factory=list)


def drive(integ, state, buf: RunBuffers, *, n_steps: int, sample_every: int, dt: float,
          snap_steps: Sequence[int] = (), threads: _Threads | None = None,
          chunk_steps: int | None = None, checkpoint_interval: float = 300.0,
          save_checkpoint: Callable[[], None] | None = None, progress: bool = False,
          label: str = "", observer: Callable[[dict], None] | None = None,
          diverged: Callable[[int], str] | None = None, to_host=np.asarray,
          say: Callable[[str], None] = lambda _msg: None) -> None:
    """Advance ``state`` by ``integ`` until step ``n_steps``, filling ``buf``.

    Chunks of ``chunk_steps`` steps (None: about one second of work), cut at the snapshot
    steps ``snap_steps``; ``save_checkpoint()`` every ``checkpoint_interval`` seconds and on
    SIGINT/SIGTERM (deferred to the end of a chunk, so a checkpoint never holds a state
    ahead of its records; then KeyboardInterrupt). A non-finite kinetic energy in the last
    record raises IntegrationDiverged with ``diverged(step)``. ``observer(info)`` after
    every chunk (step, n_steps, time, wall)."""
    threads = threads or _Threads(False)
    bar = _Progress(progress, n_steps, label)
    bar.update(state.step)
    last_ckpt = time.perf_counter()
    per_step = None
    stop: list[int] = []
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, lambda signum, _frame: stop.append(signum))
    try:
        while state.step < n_steps:
            todo = n_steps - state.step
            if chunk_steps is not None:
                n = int(chunk_steps)
            elif per_step is None:
                n = 16
            else:
                n = int(max(1, min(1.0 / per_step, 1e7)))
            n = min(n, todo)
            nxt = [s for s in snap_steps if s > state.step]
            if nxt:
                n = min(n, nxt[0] - state.step)
            n, timed = threads.chunk(n)
            t0 = time.perf_counter()
            recs, first, snap = integ.advance(state, n, sample_every, nxt[0] if nxt else -1)
            wall = time.perf_counter() - t0
            per_step = max(wall / n, 1e-9)
            threads.measured(per_step, timed)
            if len(recs):
                buf.records[first:first + len(recs)] = recs
                buf.n_done = first + len(recs)
            if snap is not None:
                buf.snapshots.append((state.step, np.array(to_host(snap[0])),
                                      np.array(to_host(snap[1]))))
            if len(recs) and not np.isfinite(recs[-1, kernels.REC_KE]).all():
                raise IntegrationDiverged(diverged(state.step) if diverged else
                                          f"the integration diverged at step {state.step}")
            bar.update(state.step)
            if stop:
                bar.close()
                if save_checkpoint is not None:
                    save_checkpoint()
                    say(f"interrupted at step {state.step} of {n_steps}: checkpoint written")
                raise KeyboardInterrupt
            if (save_checkpoint is not None and state.step < n_steps
                    and time.perf_counter() - last_ckpt >= checkpoint_interval):
                save_checkpoint()
                last_ckpt = time.perf_counter()
            if observer is not None:
                observer({"step": state.step, "n_steps": n_steps, "time": state.step * dt,
                          "wall": wall})
    finally:
        bar.close()
        threads.restore()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
