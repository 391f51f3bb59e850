"""The study's cost model: the seconds and bytes of each of its tasks on this machine.

:func:`measure_costs` times the real kernels on small synthetic systems (a FIRE packing of
FIRE_N disks and its tiling to 2^13 disks, in exact equilibrium; a few seconds in all) and
returns a :class:`CostModel`: costs at the measured size, and stated exponents for how
each grows with N. The exponents come from the figures of BENCHMARKS.md (sections 1, 3, 4
and 4b, N = 2^14-2^21); the coefficients are this machine's. With N_s the disks of the
step timings, nb_s the block size timed (the study's) and w(nb) = 1 + VECTOR_FRACTION
(nb - 1) the cost of a block of nb vectors in units of a lone vector:

    velocity-Verlet step      t = c N (N / N_s)^(EXPLICIT_EXPONENT - 1) w(nb) / w(nb_s)
    a recorded step, extra    t = r N (N / N_s)^(EXPLICIT_EXPONENT - 1) w(nb) / w(nb_s)
    Crank-Nicolson step       t = s (N / N_s)^CN_STEP_EXPONENT w(nb) / w(nb_s)
    its factorisation         t = f (N / N_s)^CN_FACTOR_EXPONENT
    FIRE, one packing         t = i(N) N c_fire,  i(N) = FIRE_ITERATIONS_PREFACTOR
                                                         N^FIRE_ITERATIONS_EXPONENT
                              (FIRE with domains, from minimizers.DOMAIN_FIRE_MIN_N on:
                              DOMAIN_FIRE_ITERATIONS (N / 2^18)^DOMAIN_FIRE_EXPONENT)
    moduli, direct            t = m (N / N_m)^MODULI_DIRECT_EXPONENT  (N <= MODULI_DIRECT_MAX)
    moduli, AMG-CG            t = a N                                 (above)
    nonlinear step, per mode  t = u N (N / N_s)^(EXPLICIT_EXPONENT - 1)
    its record, per mode      t = q N (N / N_s)^(EXPLICIT_EXPONENT - 1)
    a neighbour-list build    t = b N (N / N_s)^(EXPLICIT_EXPONENT - 1)
    a task's set-up           t = task_fixed + task_per_disk N
    analysis, figures, report t = analysis_fixed + analysis_per_value V

with EXPLICIT_EXPONENT = 1.05 (the cost per disk is flat from 2^14 to 2^18 and 40-50 %
higher at 2^21), CN_STEP_EXPONENT = 1.13 and CN_FACTOR_EXPONENT = 1.42 (nb = 4: from a
model's 3.6 ms and 0.125 s at N = 8184 to 0.145 s per step and 18 s at 2^18 on a quiet
machine, and to 3.1 s and 544 s at 2^21 on one loaded thread, which ran 1.7-2x its quiet
times at 2^18; BENCHMARKS.md 4b), MODULI_DIRECT_EXPONENT = 1.5 (the fill of a
sparse LU of a 2D network) and VECTOR_FRACTION = 0.4 (each vector added to a block costs
0.45-0.53 of a lone one explicitly from nb = 1 to 4, 0.43 from 4 to 8, 0.33-0.57
implicitly). The explicit step is the fused kernel of ``dynamics.kernels`` (``r``: what
the recording kernel's Fourier sums and energies add to a step); the Crank-Nicolson step
is one CHOLMOD solve with nb right-hand sides, its one contact pass and a record, as the
study runs it (a record every step); the factorisation includes the assembly of S; the
nonlinear step (``u``: undamped or damped, ``q``: what a record adds) is one
``dynamics.nonlinear.NonlinearTrajectory`` step, the full contact law over its neighbour
list: a nonlinear block of nb modes is nb such trajectories, each with its own list, so it
costs nb times one (no vector fraction); ``b`` is one rebuild of such a list. A nonlinear
block builds nb + 1 lists at its start (one per mode and the equilibrium check) and
rebuilds a mode's list every time a disk has moved skin/2: a wave of amplitude |A| and
frequency Omega displaces the disks by at most |A| / Omega, so a mode with |A| / Omega <=
skin/2 never rebuilds, and one beyond rebuilds at most 4 |A| dt / (pi skin) times per step
(a path of 4 |A| / Omega per period, one build per skin/2 of it: ``list_builds``); a
task's set-up is loading the packing file, its contacts, the operator, the spectral bounds
and writing the run file; V is the number of recorded values of all runs.

c, r, s, f, u, q, b, c_fire, m, task_fixed and task_per_disk are timed on one numba
thread, as each worker of the study's local cluster runs. FIRE's iteration count does not
depend on the machine: i(N) is the fit of BENCHMARKS.md's mean counts at N = 4096-262144
(seeds 0-2).
AMG-CG at small N is dominated by its set-up, so ``a``, like the start-up and analysis
constants, is a figure of the reference machine (REFERENCE) scaled by ``speed``, the
ratio of this machine's damped explicit step to the reference's.

A study measures its model once and keeps it in its folder (``costs.json``,
:func:`study_costs`): a resumed study, and every worker, choose each block's integrator
from the same numbers. :func:`estimate` projects a study's wall time and peak memory from
a model without running anything.
"""

from __future__ import annotations

import dataclasses
import datetime
import heapq
import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from granular_sound.errors import InputError
from granular_sound.io.atomic import atomic_path
from granular_sound.jamming.minimizers import resolve_minimizer
from granular_sound.resources import (
    available_memory,
    format_bytes,
    moduli_bytes,
    packing_bytes,
    run_bytes,
)
from granular_sound.study.config import (
    StudyConfig,
    block_times,
    box_length,
    factorisation_bytes,
)
from granular_sound.version import __version__

__all__ = ["CostModel", "measure_costs", "study_costs", "estimate", "format_estimate",
           "list_builds", "cluster_plan", "ClusterPlan", "schedule", "COSTS_NAME", "V_L_ESTIMATE"]

COSTS_NAME = "costs.json"
COSTS_FORMAT = "granular-sound cost model"
COSTS_FORMAT_VERSION = 2
#: Versions :meth:`CostModel.from_dict` reads: 1 had no ``nonlinear`` costs (read with
#: none: such a model prices no nonlinear block; remove the file to measure again).
COSTS_FORMAT_READABLE = (1, 2)
NONLINEAR_KEYS = ("undamped", "damped", "record", "rebuild")
#: Bytes per disk and mode a nonlinear run holds besides ``resources.run_bytes`` (its
#: trajectories' state and neighbour lists: ``dynamics.nonlinear.simulate_nonlinear``'s
#: own memory check).
NONLINEAR_BYTES_PER_DISK_MODE = 300.0

EXPLICIT_EXPONENT = 1.05  # BENCHMARKS.md 4
CN_STEP_EXPONENT = 1.13  # BENCHMARKS.md 4b
CN_FACTOR_EXPONENT = 1.42  # BENCHMARKS.md 4b
VECTOR_FRACTION = 0.4  # BENCHMARKS.md 4 and 4b
MODULI_DIRECT_EXPONENT = 1.5
MODULI_DIRECT_MAX = 100_000  # = statics.elasticity.DIRECT_MAX_PARTICLES (no scipy import)
FIRE_ITERATIONS_PREFACTOR = 29.8  # iterations = 29.8 N^0.556 (BENCHMARKS.md 1, seeds 0-2)
FIRE_ITERATIONS_EXPONENT = 0.556
#: FIRE with domains (the minimiser ``auto`` runs from 2^17 disks on): iterations at 2^18
#: (mean of seeds 0-2: 21542) and their growth with N (64008 at 2^21, seed 0:
#: (64008 / 21542)^(1/3) = 2^0.52 per doubling; BENCHMARKS.md 1, "FIRE with domains")
DOMAIN_FIRE_ITERATIONS = 21500.0
DOMAIN_FIRE_EXPONENT = 0.52
V_L_ESTIMATE = 0.78  # v_L(0) at phi = 0.9 (moduli of the small preset: 0.775)
#: Resident bytes of one process of the study (interpreter, numpy, scipy, numba, xarray,
#: dask; peak RSS of the small preset's largest process, BENCHMARKS.md 6) besides the
#: estimates of ``resources``.
PROCESS_BYTES = 400e6

FIRE_N = 2048  # disks of the FIRE packing that is timed, then tiled
STEP_TILES = (2, 2)  # its tiling for the step timings: 2^13 disks
MEASURE_SEED = 90210
MEASURE_EPS = 0.2  # eps of the damped step timings

#: Figures of the reference machine, each scaled by ``speed``: the damped explicit step of
#: a block of four (s per step and disk, one thread) that ``speed`` compares with, timed
#: by :func:`measure_costs` with the start-up and analysis figures below (the tiny preset
#: on a 2 vCPU AMD EPYC KVM guest, loaded, 2026-12-17); AMG-CG moduli (s per disk: 126 s
#: at 2^18, BENCHMARKS.md 3); the process's imports, the local cluster's start and its
#: workers' first imports (s); analysis, figures and report (s, and s per recorded
#: value: 32 s for the tiny preset's 0.62 million values, 54 s for the small preset's 3.6
#: million in BENCHMARKS.md 6).
REFERENCE = {
    "explicit_damped_nb4": 71e-9,
    "moduli_iterative": 126.0 / 2**18,
    "startup": 7.0,
    "analysis_fixed": 27.0,
    "analysis_per_value": 7.4e-6,
}


def _number(name: str, v, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
            or v < 0 or (positive and v == 0):
        raise InputError(f"cost model: {name} = {v!r}: must be a finite number "
                         f"{'> 0' if positive else '>= 0'}")
    return float(v)


def block_weight(nb: int, fraction: float = VECTOR_FRACTION) -> float:
    """w(nb) = 1 + fraction (nb - 1): the cost of a block of nb vectors in units of one."""
    return 1.0 + fraction * (int(nb) - 1)


def _per_disk(explicit: dict, nb: int, key: str, fraction: float = VECTOR_FRACTION) -> float:
    """Seconds per step and disk of a block of nb vectors: the timed figure of that block
    size, else the nearest timed one scaled by w(nb) / w(nb_timed)."""
    if str(int(nb)) in explicit:
        return explicit[str(int(nb))][key]
    near = min((int(b) for b in explicit), key=lambda b: (abs(b - int(nb)), b))
    return explicit[str(near)][key] * block_weight(nb, fraction) / block_weight(near, fraction)


@dataclass
class CostModel:
    """Seconds of each kind of work of the study on one machine (module docstring).

    ``explicit`` maps a block size nb (as a string) to the seconds per step and disk at
    ``n_step`` disks: ``undamped`` (eps = 0), ``damped`` (eps > 0) and ``record`` (what a
    recorded step costs on top). Crank-Nicolson: ``cn_step`` s per step (a block of
    ``cn_nb``) and ``cn_factor`` s per factorisation, both at ``n_step`` disks. FIRE:
    ``fire_iteration`` s per iteration and disk. Moduli: ``moduli_direct`` s at
    ``moduli_n`` disks, ``moduli_iterative`` s per disk. ``nonlinear``: the full contact
    law's step of one mode (one ``NonlinearTrajectory``), s per step and disk at ``n_step``
    disks, ``undamped``, ``damped`` and ``record``, and ``rebuild``, s per disk of one
    neighbour-list build; empty in a model without them (format_version 1), which prices
    no nonlinear block. Every value is finite and >= 0.
    """

    n_step: int
    explicit: dict[str, dict[str, float]]
    cn_nb: int
    cn_step: float
    cn_factor: float
    fire_n: int
    fire_iteration: float
    moduli_n: int
    moduli_direct: float
    moduli_iterative: float
    task_fixed: float
    task_per_disk: float
    startup: float
    analysis_fixed: float
    analysis_per_value: float
    speed: float = 1.0
    fire_iterations_measured: int = 0
    explicit_exponent: float = EXPLICIT_EXPONENT
    cn_step_exponent: float = CN_STEP_EXPONENT
    cn_factor_exponent: float = CN_FACTOR_EXPONENT
    vector_fraction: float = VECTOR_FRACTION
    moduli_direct_exponent: float = MODULI_DIRECT_EXPONENT
    moduli_direct_max: int = MODULI_DIRECT_MAX
    fire_iterations_prefactor: float = FIRE_ITERATIONS_PREFACTOR
    fire_iterations_exponent: float = FIRE_ITERATIONS_EXPONENT
    threads: int = 1
    machine: str = ""
    created: str = ""
    version: str = __version__
    measure_seconds: float = 0.0
    notes: dict = field(default_factory=dict)
    nonlinear: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    # ----------------------------------------------------------------- validation
    def validate(self) -> CostModel:
        """InputError unless every size is an integer >= 1 and every cost a finite number
        >= 0 (the exponents and ``speed`` > 0), with timings for at least one block size."""
        for name in ("n_step", "cn_nb", "fire_n", "moduli_n", "moduli_direct_max", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"cost model: {name} = {v!r}: must be an integer >= 1")
        for name in ("cn_step", "cn_factor", "fire_iteration", "moduli_direct",
                     "moduli_iterative", "task_fixed", "task_per_disk", "startup",
                     "analysis_fixed", "analysis_per_value", "measure_seconds"):
            _number(name, getattr(self, name))
        for name in ("speed", "explicit_exponent", "cn_step_exponent", "cn_factor_exponent",
                     "moduli_direct_exponent", "fire_iterations_prefactor",
                     "fire_iterations_exponent"):
            _number(name, getattr(self, name), positive=True)
        _number("vector_fraction", self.vector_fraction)
        if not isinstance(self.explicit, dict) or not self.explicit:
            raise InputError("cost model: explicit: needs the step costs of at least one "
                             "block size")
        for nb, row in self.explicit.items():
            if not (isinstance(nb, str) and nb.isdigit() and int(nb) >= 1):
                raise InputError(f"cost model: explicit block size {nb!r}: must be an "
                                 "integer >= 1 (written as a string)")
            if not isinstance(row, dict) or set(row) != {"undamped", "damped", "record"}:
                raise InputError(f"cost model: explicit[{nb!r}] must hold exactly "
                                 "undamped, damped and record")
            for key, v in row.items():
                _number(f"explicit[{nb!r}].{key}", v)
        if not isinstance(self.nonlinear, dict) or (
                self.nonlinear and set(self.nonlinear) != set(NONLINEAR_KEYS)):
            raise InputError("cost model: nonlinear must be empty or hold exactly "
                             f"{', '.join(NONLINEAR_KEYS)}")
        for key, v in self.nonlinear.items():
            _number(f"nonlinear.{key}", v)
        return self

    # -------------------------------------------------------------------- the model
    def _explicit_per_disk(self, nb: int, key: str) -> float:
        return _per_disk(self.explicit, nb, key, self.vector_fraction)

    def _explicit_scale(self, n: float) -> float:
        return float(n) * (float(n) / self.n_step) ** (self.explicit_exponent - 1.0)

    def explicit_step(self, n: float, nb: int, eps: float) -> float:
        """Seconds of one velocity-Verlet step of a block of nb vectors on n disks."""
        key = "damped" if eps > 0 else "undamped"
        return self._explicit_per_disk(nb, key) * self._explicit_scale(n)

    def explicit_record(self, n: float, nb: int) -> float:
        """Seconds a recorded step costs on top of a plain one."""
        return self._explicit_per_disk(nb, "record") * self._explicit_scale(n)

    def explicit_seconds(self, n: float, nb: int, eps: float, n_steps: float,
                         n_records: float) -> float:
        """A velocity-Verlet run: ``n_steps`` steps of which ``n_records`` are recorded."""
        return (float(n_steps) * self.explicit_step(n, nb, eps)
                + float(n_records) * self.explicit_record(n, nb))

    def _nonlinear(self, key: str) -> float:
        if not self.nonlinear:
            raise InputError("cost model: it has no nonlinear step costs (a model of "
                             "format_version 1, measured before they were timed), so it "
                             "cannot price the blocks of a nonlinear study; remove its "
                             "costs.json to measure again")
        return self.nonlinear[key]

    def nonlinear_step(self, n: float, eps: float) -> float:
        """Seconds of one step of one mode under the full contact law on n disks."""
        key = "damped" if eps > 0 else "undamped"
        return self._nonlinear(key) * self._explicit_scale(n)

    def nonlinear_record(self, n: float) -> float:
        """Seconds a recorded nonlinear step of one mode costs on top of a plain one."""
        return self._nonlinear("record") * self._explicit_scale(n)

    def list_build(self, n: float) -> float:
        """Seconds of one neighbour-list build of a nonlinear trajectory on n disks."""
        return self._nonlinear("rebuild") * self._explicit_scale(n)

    def nonlinear_seconds(self, n: float, nb: int, eps: float, n_steps: float,
                          n_records: float, builds: float) -> float:
        """A nonlinear run of nb modes (nb trajectories): ``n_steps`` steps of which
        ``n_records`` are recorded, each mode's, and ``builds`` list builds in all."""
        return (int(nb) * (float(n_steps) * self.nonlinear_step(n, eps)
                           + float(n_records) * self.nonlinear_record(n))
                + float(builds) * self.list_build(n))

    def implicit_step(self, n: float, nb: int) -> float:
        """Seconds of one Crank-Nicolson step (recorded) of a block of nb vectors."""
        w = block_weight(nb, self.vector_fraction) / block_weight(self.cn_nb,
                                                                  self.vector_fraction)
        return self.cn_step * (float(n) / self.n_step) ** self.cn_step_exponent * w

    def factorisation(self, n: float) -> float:
        """Seconds of the sparse Cholesky factorisation of S on n disks."""
        return self.cn_factor * (float(n) / self.n_step) ** self.cn_factor_exponent

    def implicit_seconds(self, n: float, nb: int, n_steps: float) -> float:
        """A Crank-Nicolson run: its factorisation and ``n_steps`` recorded steps."""
        return self.factorisation(n) + float(n_steps) * self.implicit_step(n, nb)

    def fire_iterations(self, n: float, minimizer: str = "fire") -> float:
        """FIRE iterations to jam n disks (phi = 0.9, max |F| < 1e-9) by ``minimizer``
        ("fire", "domain-fire", or "auto" resolved by ``jamming.minimizers``; "newton"
        is priced as FIRE: its FIRE part is most of it)."""
        if resolve_minimizer(minimizer, int(n)) == "domain-fire":
            return DOMAIN_FIRE_ITERATIONS * (float(n) / 2**18) ** DOMAIN_FIRE_EXPONENT
        return self.fire_iterations_prefactor * float(n) ** self.fire_iterations_exponent

    def pack_seconds(self, n: float, minimizer: str = "fire") -> float:
        """Making one packing of n disks by ``minimizer`` (see :meth:`fire_iterations`)."""
        return self.fire_iterations(n, minimizer) * float(n) * self.fire_iteration

    def moduli_seconds(self, n: float) -> float:
        """The elastic moduli of one packing of n disks."""
        if n <= self.moduli_direct_max:
            return self.moduli_direct * (float(n) / self.moduli_n) ** self.moduli_direct_exponent
        return self.moduli_iterative * float(n)

    def task_overhead(self, n: float) -> float:
        """A task's set-up and output around its work, on n disks."""
        return self.task_fixed + self.task_per_disk * float(n)

    def analysis_seconds(self, n_values: float) -> float:
        """Analysis, figures and report of runs holding ``n_values`` recorded values."""
        return self.analysis_fixed + self.analysis_per_value * float(n_values)

    # ---------------------------------------------------------------------- storage
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {"format": COSTS_FORMAT, "format_version": COSTS_FORMAT_VERSION, **d}

    @classmethod
    def from_dict(cls, d: dict) -> CostModel:
        """The model of :meth:`to_dict`; InputError for another format, a missing or an
        unknown field, or a value :meth:`validate` refuses."""
        if not isinstance(d, dict):
            raise InputError("cost model: not a JSON object")
        if d.get("format") != COSTS_FORMAT:
            raise InputError(f"cost model: format {d.get('format')!r}: expected {COSTS_FORMAT!r}")
        version = d.get("format_version")
        if isinstance(version, bool) or version not in COSTS_FORMAT_READABLE:
            raise InputError(f"cost model: format_version {version!r}: this version reads "
                             f"{', '.join(map(str, COSTS_FORMAT_READABLE))}")
        body = {k: v for k, v in d.items() if k not in ("format", "format_version")}
        if version == 1 and "nonlinear" in body:
            raise InputError("cost model: unknown field(s) ['nonlinear'] in format_version 1")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(body) - set(fields))
        if unknown:
            raise InputError(f"cost model: unknown field(s) {unknown}")
        missing = sorted(n for n, f in fields.items() if n not in body
                         and f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
        if missing:
            raise InputError(f"cost model: missing field(s) {missing}")
        return cls(**body)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json(cls, text: str) -> CostModel:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"cost model: not valid JSON ({exc})") from None
        return cls.from_dict(d)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to ``path`` atomically."""
        with atomic_path(path) as tmp:
            tmp.write_text(self.to_json() + "\n")
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> CostModel:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise InputError(f"cost model {str(p)!r} cannot be read "
                             f"({exc.strerror or exc})") from None
        try:
            return cls.from_json(text)
        except InputError as exc:
            raise InputError(f"{str(p)!r}: {exc}") from None


# ------------------------------------------------------------------- measurement
def _per_call(run: Callable[[int], object], min_time: float, repeats: int = 3) -> float:
    """Seconds per unit of ``run(n)`` (n units of work): the median of ``repeats`` timings
    of ~min_time / repeats seconds each, after one warm-up call."""
    run(1)
    n = 1
    while True:
        t0 = time.perf_counter()
        run(n)
        wall = time.perf_counter() - t0
        if wall >= min_time / repeats or n >= 1 << 20:
            break
        n = max(2 * n, int(n * 1.2 * min_time / repeats / max(wall, 1e-6)))
    times = [wall / n]
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        run(n)
        times.append((time.perf_counter() - t0) / n)
    return sorted(times)[len(times) // 2]


def _block(packing, nb: int):
    from granular_sound.dynamics.waves import as_modes, mode_block

    modes = as_modes([(1 + i // 4, "LT"[i % 2], "xy"[(i // 2) % 2]) for i in range(nb)])
    return modes, *mode_block(packing.box, modes)


def _step_costs(packing, op, nb: int, min_time: float) -> dict[str, float]:
    """Seconds per step and disk of velocity Verlet: undamped, damped, and a record."""
    from granular_sound.dynamics.backends import NumbaBackend
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.dynamics.waves import initial_velocities

    _, k, e = _block(packing, nb)
    r0 = packing.positions[op.active]
    v0 = initial_velocities(r0, k, e)
    out = {}
    for key, eps, every in (("undamped", 0.0, 1 << 40), ("damped", MEASURE_EPS, 1 << 40),
                            ("recorded", MEASURE_EPS, 1)):
        integ = Integrator(op, r0, eps, 0.05, k, False, NumbaBackend())
        state, _ = integ.start(v0)
        out[key] = _per_call(lambda n, i=integ, s=state, ev=every: i.advance(s, n, ev),
                             min_time) / op.n
    return {"undamped": out["undamped"], "damped": out["damped"],
            "record": max(out["recorded"] - out["damped"], 0.0)}


def _implicit_costs(packing, op, nb: int, min_time: float) -> tuple[float, float]:
    """(seconds of the factorisation, seconds per recorded step) of Crank-Nicolson."""
    from granular_sound.dynamics.implicit import CrankNicolson
    from granular_sound.dynamics.waves import initial_velocities

    _, k, e = _block(packing, nb)
    r0 = packing.positions[op.active]
    t0 = time.perf_counter()
    cn = CrankNicolson(op, r0, MEASURE_EPS, 2.0, k)
    factor = time.perf_counter() - t0
    state, _ = cn.start(initial_velocities(r0, k, e))
    return factor, _per_call(lambda n: cn.advance(state, n, 1), min_time)


def _nonlinear_costs(packing, op, min_time: float) -> dict[str, float]:
    """Seconds per step and disk of one nonlinear trajectory (the first mode of the study's
    block, dt = 0.05, |A| = 1e-3: no rebuild while timed), undamped, damped and what a
    record adds; and seconds per disk of one rebuild of its neighbour list (what a step
    costs with a rebuild after it, skin/2 = 0 as the trigger, on top of a damped one)."""
    import numpy as np

    from granular_sound.dynamics.nonlinear import (
        DEFAULT_SKIN,
        N_NL_FIELDS,
        NonlinearTrajectory,
    )
    from granular_sound.dynamics.waves import initial_velocities
    from granular_sound.jamming.neighbors import fitted_skin

    _, k, e = _block(packing, 1)
    r0 = packing.positions[op.active]
    diam = packing.diameters[op.active]
    v0 = np.ascontiguousarray(initial_velocities(r0, k, e)[:, :, 0])
    skin = fitted_skin(DEFAULT_SKIN, packing.box, diam)
    out = {}
    for key, eps, every in (("undamped", 0.0, 1 << 40), ("damped", MEASURE_EPS, 1 << 40),
                            ("recorded", MEASURE_EPS, 1)):
        tr = NonlinearTrajectory(r0, diam, packing.box, eps, 0.05, k[0], skin)
        tr.start(v0)
        buf = [np.zeros((2, N_NL_FIELDS))]

        def run(n, tr=tr, buf=buf, every=every):
            tr.step = 0  # the records of every call from row 1 on
            if every == 1 and len(buf[0]) < n + 1:
                buf[0] = np.zeros((n + 1, N_NL_FIELDS))
            tr.advance(n, every, buf[0])

        out[key] = _per_call(run, min_time) / op.n
        if key == "damped":  # a rebuild after every step: the run's own rebuild path
            tr.d2_limit = 0.0
            out["rebuilt"] = _per_call(run, min_time) / op.n
    return {"undamped": out["undamped"], "damped": out["damped"],
            "record": max(out["recorded"] - out["damped"], 0.0),
            "rebuild": max(out["rebuilt"] - out["damped"], 0.0)}


def _task_seconds(packing, folder: Path, nb: int) -> float:
    """Wall seconds of a task with (almost) no steps: load the packing file, simulate
    4 recorded steps of a block of nb vectors, write the run file."""
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.io.formats import save_packing
    from granular_sound.io.loading import load_packing

    path = folder / f"p{packing.n}.h5"
    save_packing(path, packing)
    modes, _, _ = _block(packing, nb)
    t0 = time.perf_counter()
    p, st = load_packing(path, allow_relax=False)
    simulate(p, st, eps=MEASURE_EPS, modes=modes, t_max=0.2, dt=0.05, sample_every=1,
             out=folder / f"r{packing.n}.nc", progress=False, overwrite=True)
    return time.perf_counter() - t0


def _load_io() -> None:
    """Import what a run file's writing needs (xarray, h5netcdf, and the array modules
    xarray probes when it first builds a Dataset)."""
    import numpy as np
    import xarray as xr

    xr.Dataset({"x": ("t", np.zeros(2))}).copy(deep=True)


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} CPUs, {platform.system()} {platform.machine()}"


def measure_costs(nb: int = 4, threads: int = 1, min_time: float = 0.15) -> CostModel:
    """Time the study's kernels here and return the :class:`CostModel` (a few seconds).

    A FIRE packing of FIRE_N disks (timed per iteration and disk; its direct moduli timed),
    tiled to 2^13 disks for velocity Verlet (a block of ``nb`` vectors, eps = 0 and
    MEASURE_EPS, plain and recorded steps: ``min_time`` seconds each), the nonlinear step
    of one mode (the same three, and a rebuild of its neighbour list), Crank-Nicolson
    (factorisation, recorded steps of a block of ``nb``), and two tasks without steps (the
    set-up of every task at both sizes). Runs on ``threads`` numba threads (a worker of the
    study's local cluster runs one)."""
    import tempfile

    import numba

    from granular_sound.jamming.packing import analyse, make_packing
    from granular_sound.operators.contact_operator import build_operator
    from granular_sound.statics.elasticity import moduli

    if isinstance(nb, bool) or not isinstance(nb, int) or nb < 1:
        raise InputError(f"nb = {nb!r}: must be an integer >= 1")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InputError(f"threads = {threads!r}: must be an integer >= 1")
    if not (isinstance(min_time, int | float) and math.isfinite(min_time) and min_time > 0):
        raise InputError(f"min_time = {min_time!r}: must be a number > 0 (s)")
    start = time.perf_counter()
    old_threads = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        make_packing(64, MEASURE_SEED)  # loads FIRE's kernels: not part of an iteration
        t0 = time.perf_counter()
        base = make_packing(FIRE_N, MEASURE_SEED)
        fire_wall = time.perf_counter() - t0
        iterations = int(base.metadata["iterations"])
        base_state = analyse(base)
        moduli(base, base_state, method="direct")  # warm-up
        t0 = time.perf_counter()
        moduli(base, base_state, method="direct")
        t_moduli = time.perf_counter() - t0
        big = base.tiled(*STEP_TILES)
        op = build_operator(big, analyse(big), reorder=True)
        explicit = {str(nb): _step_costs(big, op, nb, min_time)}
        nonlinear = _nonlinear_costs(big, op, min_time)
        factor, cn_step = _implicit_costs(big, op, nb, min_time)
        with tempfile.TemporaryDirectory(prefix="costs-") as tmp:
            folder = Path(tmp)
            _load_io()  # a worker imports these once, not per task
            t_small = _task_seconds(base, folder, nb)
            t_big = _task_seconds(big, folder, nb)
    finally:
        numba.set_num_threads(old_threads)
    steps = 4 * (explicit[str(nb)]["damped"] + explicit[str(nb)]["record"])
    t_small -= steps * base.n
    t_big -= steps * big.n
    per_disk = max((t_big - t_small) / (big.n - base.n), 0.0)
    fixed = max(t_small - per_disk * base.n, 0.0)
    speed = _per_disk(explicit, 4, "damped", VECTOR_FRACTION) / REFERENCE["explicit_damped_nb4"]
    return CostModel(
        n_step=int(op.n), explicit=explicit, cn_nb=nb, cn_step=cn_step, cn_factor=factor,
        fire_n=FIRE_N, fire_iteration=fire_wall / (iterations * FIRE_N),
        fire_iterations_measured=iterations, moduli_n=int(base.n), moduli_direct=t_moduli,
        moduli_iterative=REFERENCE["moduli_iterative"] * speed, task_fixed=fixed,
        task_per_disk=per_disk, startup=REFERENCE["startup"] * speed,
        analysis_fixed=REFERENCE["analysis_fixed"] * speed,
        analysis_per_value=REFERENCE["analysis_per_value"] * speed, speed=speed,
        threads=threads, machine=_machine(), nonlinear=nonlinear,
        created=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        measure_seconds=time.perf_counter() - start,
        notes={"load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
    )


_MEASURED: dict[tuple, CostModel] = {}


def study_costs(root: str | os.PathLike, nb: int = 4,
                echo: Callable[[str], None] | None = None) -> CostModel:
    """The cost model of the study folder ``root``: read from its ``costs.json`` if there,
    else measured (once per process and block size nb), written there atomically and
    announced through ``echo``. A file that cannot be read is refused (InputError): remove
    it to measure again."""
    say = echo or (lambda _msg: None)
    path = Path(root) / COSTS_NAME
    if path.exists():
        return CostModel.load(path)
    key = (int(nb), 1)
    if key not in _MEASURED:
        _MEASURED[key] = measure_costs(nb=nb)
    model = _MEASURED[key]
    model.save(path)
    say(f"cost model: measured in {model.measure_seconds:.1f} s, written to {path}")
    return model


# --------------------------------------------------------------------- projection
class ClusterPlan(NamedTuple):
    """The study's local cluster: ``budgets``, the bytes each worker may hold before Dask's
    nanny stops it (one per worker; None when the machine's memory is unknown), of which
    the first ``factorising`` may run a block that holds a Crank-Nicolson factorisation
    (all of them when each fits the study's largest task), and ``note``: why the cluster
    is not one such worker per core ('' when it is)."""

    workers: int
    budgets: tuple[int, ...] | None
    factorising: int
    note: str

    @property
    def mixed(self) -> bool:
        """Whether some workers may not hold a factorisation (the blocks that do are then
        placed on the others: ``study.tasks``)."""
        return self.factorising < self.workers


def cluster_plan(cfg: StudyConfig, requested: int | None = None,
                 cores: int | None = None) -> ClusterPlan:
    """The workers of the study's local cluster and the memory of each: ``requested``, else
    the CPU count (``cores``), as far as they fit in the memory of
    ``resources.available_memory``. Each task is estimated as ``PROCESS_BYTES`` +
    :meth:`StudyConfig.memory_estimate`: the largest (a Crank-Nicolson block with its
    factorisation, when the study may run one) and the largest of every other kind. As
    many workers as can each hold the largest task (at least one) may run any task; the
    cores left get workers for the other tasks, as many as fit beside them. The memory
    left over is shared evenly. A ``requested`` count that does not fit is refused
    (InputError), before any work."""
    big = PROCESS_BYTES + cfg.memory_estimate()[0]
    small = PROCESS_BYTES + cfg.memory_estimate(factorise=False)[0]
    n = requested or cores or os.cpu_count() or 1
    have, source = available_memory()
    if have is None:
        return ClusterPlan(n, None, n, "")
    b = min(n, max(1, int(have // big)))
    s = 0 if small >= big or b * big > have else min(n - b, int((have - b * big) // small))
    w = b + s
    if requested and w < requested:
        raise InputError(
            f"workers = {requested}: a worker that may run the largest task needs "
            f"{format_bytes(big)}, one for the other tasks {format_bytes(small)}; {source} "
            f"is {format_bytes(have)}: at most {w} fit ({b} for the largest tasks; or set "
            "GRANULAR_SOUND_MEMORY)")
    if s == 0:
        note = "" if b == n else (f"{b} worker(s), not {n}: each may run a task of up to "
                                  f"{format_bytes(big)} and {source} is {format_bytes(have)}")
        return ClusterPlan(b, (int(have // b),) * b, b, note)
    spare = (have - b * big - s * small) / w
    budgets = (int(big + spare),) * b + (int(small + spare),) * s
    note = (f"{w} workers{'' if w == n else f', not {n}'}: {b} may run a block that holds "
            f"a Crank-Nicolson factorisation (tasks of up to {format_bytes(big)}), {s} "
            f"every other task (up to {format_bytes(small)}); {source} is "
            f"{format_bytes(have)}")
    return ClusterPlan(w, budgets, b, note)


def schedule(jobs: list[tuple[str, float, tuple]], workers: int, factorising: int | None = None,
             factorises: frozenset[str] | set[str] = frozenset()) -> dict[str, tuple]:
    """{key: (start, end)} of ``jobs`` (key, seconds, dependency keys) run by ``workers``
    workers, each taking the earliest-submitted job whose dependencies are done (the order
    in which the study submits its tasks to Dask) and that it may run: the jobs in
    ``factorises`` only the first ``factorising`` workers (None: all of them)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers = {workers!r}: must be an integer >= 1")
    big = workers if factorising is None else factorising
    if isinstance(big, bool) or not isinstance(big, int) or not 1 <= big <= workers:
        raise InputError(f"factorising workers = {factorising!r}: must be an integer in "
                         f"[1, {workers}]")
    free = [(0.0, w) for w in range(workers)]
    done: dict[str, tuple] = {}
    pending = list(jobs)
    while pending:
        t, w = heapq.heappop(free)
        i = next((j for j, (key, _, deps) in enumerate(pending)
                  if (w < big or key not in factorises)
                  and all(d in done and done[d][1] <= t for d in deps)), None)
        if i is None:  # wait for the next job to end or another worker to start one
            later = [end for _, end in done.values() if end > t] + [f for f, _ in free if f > t]
            if not later:
                if w < big:
                    raise ValueError("jobs whose dependencies never finish")
                continue  # a worker that may run none of the jobs left
            heapq.heappush(free, (min(later), w))
            continue
        key, seconds, _ = pending.pop(i)
        done[key] = (t, t + float(seconds))
        heapq.heappush(free, (t + float(seconds), w))
    return done


def list_builds(cfg: StudyConfig, k_index: int, lx: float, v_l: float, v_t: float,
                dt: float, n_steps: float) -> float:
    """Neighbour-list builds of a nonlinear block (module docstring): one per mode and one
    for the equilibrium check at the start, then per mode of frequency Omega = v k (v_l or
    v_t) 4 |A| dt / (pi skin) per step where its largest displacement |A| / Omega passes
    skin/2, none where it does not."""
    k = 2 * math.pi * int(k_index) / lx
    rate = 4.0 * cfg.amplitude * dt / (math.pi * cfg.skin)
    builds = 1.0
    for pol in cfg.pols:
        omega = (v_l if pol == "L" else v_t) * k
        moving = cfg.amplitude / omega > 0.5 * cfg.skin
        builds += len(cfg.dirs) * (1.0 + (rate * float(n_steps) if moving else 0.0))
    return builds


def _block_plan(cfg: StudyConfig, lx: float, v_l: float, v_t: float, model: CostModel,
                block_steps: Callable) -> list[dict]:
    """Every (eps, wave index) block as the study runs it: integrator, step, records (and,
    nonlinear, its dynamics and neighbour-list builds)."""
    c = cfg.to_dict()
    nb = len(cfg.pols) * len(cfg.dirs)
    plan = []
    for eps in cfg.eps:
        for k in cfg.k_indices:
            t_max, sample_dt = block_times(c, k, lx, v_l, v_t)
            period_l = lx / (v_l * k)
            dt, every, scheme = block_steps(c, eps, t_max, sample_dt, period_l, model)
            intervals = max(1, int(math.floor(t_max / (every * dt) * (1 + 1e-12))))
            n_steps = intervals * every
            extra = {}
            if cfg.nonlinear:
                builds = list_builds(cfg, k, lx, v_l, v_t, dt, n_steps)
                work = model.nonlinear_seconds(cfg.n, nb, eps, n_steps, intervals, builds)
                extra = {"dynamics": "nonlinear", "list_builds": builds}
            elif scheme == "crank-nicolson":
                work = model.implicit_seconds(cfg.n, nb, n_steps)
            else:
                work = model.explicit_seconds(cfg.n, nb, eps, n_steps, intervals)
            plan.append({"eps": float(eps), "k_index": int(k), "integrator": scheme,
                         "dt": float(dt), "sample_every": int(every), "n_steps": n_steps,
                         "n_records": intervals + 1, "t_max": intervals * every * dt,
                         "seconds": work + model.task_overhead(cfg.n), **extra})
    return plan


def _fig1_seconds(cfg: StudyConfig, model: CostModel, timestep: Callable, v_t: float
                  ) -> tuple:
    """(seconds, bytes) of the Fig. 1 task: its packing and one T wave with snapshots."""
    lx = box_length(cfg.fig1_n, cfg.phi, cfg.size_ratio, cfg.fraction_large)
    k = 2 * math.pi * cfg.fig1_k_index / lx
    period = 2 * math.pi / (v_t * k)
    dt = timestep(cfg.to_dict(), cfg.fig1_eps)
    every = max(1, int(round(min(period / 40, 1.0) / dt)))
    n_steps = math.ceil(8 * period / dt)
    seconds = (model.pack_seconds(cfg.fig1_n, cfg.minimizer) + model.task_overhead(cfg.fig1_n)
               + model.explicit_seconds(cfg.fig1_n, 1, cfg.fig1_eps, n_steps, n_steps // every))
    nbytes = max(packing_bytes(cfg.fig1_n), run_bytes(cfg.fig1_n, 1, n_steps / every + 1, 4))
    return seconds, nbytes


def estimate(cfg: StudyConfig, model: CostModel, *, block_steps: Callable,
             timestep: Callable, workers: int | None = None, v_l: float = V_L_ESTIMATE,
             v_t: float = 0.30, measure: bool = False,
             background_load: float | None = None, plan: ClusterPlan | None = None) -> dict:
    """The projected wall time and peak memory of the study ``cfg`` run by ``workers``
    one-thread workers that may each run any task, or by the local cluster ``plan``
    (:func:`cluster_plan`; the default when ``workers`` is None: the study's own), stage by
    stage; nothing is run. ``block_steps`` and ``timestep`` are the study's own rules
    (``study.tasks.block_steps``, ``study.tasks.study_timestep``: this module sits below
    the task graph); sound speeds ``v_l``, ``v_t`` stand in for the moduli not yet known.
    ``measure``: the study will measure its model first (adds its seconds).
    ``background_load``: the other work on the machine (runnable processes, e.g. the load
    average before the estimate), for ``total_seconds_loaded``: with R processes wanting
    the C cores, each gets min(1, C / R) of one, so the tasks take max(1, (load + workers)
    / C) times longer and the start-up and analysis max(1, (load + 1) / C) (a model
    measured on a loaded machine is of short bursts, which the scheduler serves first).

    Returns a JSON-ready dict: ``total_seconds`` (the machine's cores to the study alone),
    ``total_seconds_loaded`` (at ``background_load``; None without it),
    ``peak_memory_bytes`` (every process of
    the study together), ``peak_process_bytes`` (its largest process),
    ``memory_available_bytes``, ``fits_in_memory``, ``stages`` (name,
    tasks, ``seconds`` of work summed over its tasks, ``start_seconds`` / ``end_seconds``
    of the stage in the projected schedule, ``peak_memory_bytes``), ``blocks`` (per
    eps x wave index: integrator, dt, steps, records, seconds per sample) and the model."""
    cfg.validate(memory=False)
    if isinstance(workers, bool) or not (workers is None or isinstance(workers, int)
                                         and workers >= 1):
        raise InputError(f"workers = {workers!r}: must be an integer >= 1")
    if plan is None and workers is None:  # as the study sizes its local cluster
        plan = cluster_plan(cfg)
    if plan is not None:
        w, factorising, workers_note = plan.workers, plan.factorising, plan.note
    else:
        w, factorising, workers_note = workers, workers, ""
    n = cfg.n
    nb = len(cfg.pols) * len(cfg.dirs)
    lx = box_length(n, cfg.phi, cfg.size_ratio, cfg.fraction_large)
    plan = _block_plan(cfg, lx, v_l, v_t, model, block_steps)
    jobs, stage_of, nbytes = [], {}, {}
    mkeys = tuple(f"moduli-{s}" for s in range(cfg.samples))
    direct = n <= model.moduli_direct_max
    for s in range(cfg.samples):
        jobs.append((f"pack-{s}", model.pack_seconds(n, cfg.minimizer) + model.task_overhead(n),
                     ()))
        stage_of[f"pack-{s}"], nbytes[f"pack-{s}"] = "pack", packing_bytes(n)
        jobs.append((mkeys[s], model.moduli_seconds(n) + model.task_overhead(n),
                     (f"pack-{s}",)))
        stage_of[mkeys[s]], nbytes[mkeys[s]] = "moduli", moduli_bytes(n, direct)
    for s in range(cfg.samples):
        for b in plan:
            key = f"sim-{s}-{b['eps']:g}-{b['k_index']}"
            jobs.append((key, b["seconds"], (f"pack-{s}", *mkeys)))
            nbytes[key] = run_bytes(n, nb, b["n_records"])
            if b.get("dynamics") == "nonlinear":
                stage_of[key] = "simulate (nonlinear)"
                nbytes[key] += NONLINEAR_BYTES_PER_DISK_MODE * n * nb
            else:
                stage_of[key] = f"simulate ({b['integrator']})"
            if b["integrator"] == "crank-nicolson":
                nbytes[key] += factorisation_bytes(n)
    if cfg.fig1:
        fig1_s, fig1_b = _fig1_seconds(cfg, model, timestep, v_t)
        # a cluster of two kinds of workers submits each task once its dependencies are
        # done (``study.tasks``): Fig. 1 before the blocks, which wait for the moduli
        jobs.insert(2 * cfg.samples if factorising < w else len(jobs), ("fig1", fig1_s, ()))
        stage_of["fig1"], nbytes["fig1"] = "fig1", fig1_b
    factorises = {k for k, st in stage_of.items() if st == "simulate (crank-nicolson)"}
    times = schedule(jobs, w, factorising, factorises)
    setup = model.startup + (model.measure_seconds if measure else 0.0)
    makespan = max(end for _, end in times.values())
    _, analysis_b = cfg.memory_estimate(lx)
    values = cfg.samples * nb * 8 * sum(b["n_records"] for b in plan)
    analysis_s = model.analysis_seconds(values)
    total = setup + makespan + analysis_s
    cores = os.cpu_count() or 1
    loaded = None
    if background_load is not None:
        load = _number("background_load", background_load)
        loaded = ((setup + analysis_s) * max(1.0, (load + 1) / cores)
                  + makespan * max(1.0, (load + w) / cores))
    processes = (w + 1) * PROCESS_BYTES

    def peak(keys) -> float:
        """Most bytes of these tasks running at once (tasks start and end in the schedule)."""
        events = sorted((times[k][e], -1 if e else 1, k) for k in keys for e in (0, 1))
        now = best = 0.0
        for _, sign, k in events:
            now += sign * nbytes[k]
            best = max(best, now)
        return best

    names = ["pack", "moduli", "simulate (verlet)", "simulate (crank-nicolson)",
             "simulate (nonlinear)", "fig1"]
    stages = [{"name": "start-up", "tasks": 0, "seconds": setup, "start_seconds": 0.0,
               "end_seconds": setup, "peak_memory_bytes": processes}]
    for name in names:
        keys = [k for k, _, _ in jobs if stage_of[k] == name]
        if not keys:
            continue
        stages.append({
            "name": name, "tasks": len(keys),
            "seconds": sum(times[k][1] - times[k][0] for k in keys),
            "start_seconds": setup + min(times[k][0] for k in keys),
            "end_seconds": setup + max(times[k][1] for k in keys),
            "peak_memory_bytes": processes + peak(keys)})
    stages.append({"name": "analysis + figures", "tasks": 1, "seconds": analysis_s,
                   "start_seconds": setup + makespan, "end_seconds": total,
                   "peak_memory_bytes": PROCESS_BYTES + analysis_b})
    peak_all = max(processes + peak([k for k, _, _ in jobs]), PROCESS_BYTES + analysis_b)
    peak_process = PROCESS_BYTES + max(max(nbytes.values()), analysis_b)
    have, source = available_memory()
    return {
        "preset": cfg.preset, "n": n, "samples": cfg.samples, "workers": w,
        "factorising_workers": factorising, "workers_note": workers_note,
        "threads_per_worker": model.threads, "total_seconds": total,
        "total_seconds_loaded": loaded, "background_load": background_load, "cores": cores,
        "peak_memory_bytes": peak_all, "peak_process_bytes": peak_process,
        "memory_available_bytes": have,
        "memory_source": source, "fits_in_memory": have is None or peak_all <= have,
        "stages": stages, "blocks": plan, "v_l": v_l, "v_t": v_t,
        "cost_model": model.to_dict(),
    }


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def format_estimate(est: dict) -> str:
    """The estimate as a Markdown table, one row per stage, and its totals."""
    m = est["cost_model"]
    lines = [f"study {est['preset']} (N = {est['n']}, {est['samples']} samples): projected "
             f"on {est['workers']} workers of {est['threads_per_worker']} thread"
             + (f" ({est['workers_note']})" if est.get("workers_note") else ""),
             "",
             "| stage | tasks | work (worker-s) | window (s) | peak memory |",
             "|---|---|---|---|---|"]
    for st in est["stages"]:
        lines.append(f"| {st['name']} | {st['tasks']} | {st['seconds']:.4g} | "
                     f"{st['start_seconds']:.4g}-{st['end_seconds']:.4g} | "
                     f"{format_bytes(st['peak_memory_bytes'])} |")
    implicit = [b for b in est["blocks"] if b["integrator"] == "crank-nicolson"]
    nonlinear = [b for b in est["blocks"] if b.get("dynamics") == "nonlinear"]
    by_eps: dict[float, list[int]] = {}
    for b in implicit:
        by_eps.setdefault(b["eps"], []).append(b["k_index"])
    where = "; ".join(f"eps {e:g}: k {', '.join(map(str, ks))}" for e, ks in by_eps.items())
    have = est["memory_available_bytes"]
    fits = "" if est["fits_in_memory"] else " (does NOT fit)"
    lines += ["",
              f"blocks (eps x wave index): {len(est['blocks']) - len(implicit)} velocity "
              f"Verlet" + (f" ({len(nonlinear)} on the full contact law, nonlinear)"
                           if nonlinear else "")
              + f", {len(implicit)} Crank-Nicolson" + (f" ({where})" if where else ""),
              f"total: {_duration(est['total_seconds'])} ({est['total_seconds']:.4g} s) with "
              f"the {est['cores']} cores to the study"
              + (f", {_duration(est['total_seconds_loaded'])} if the load "
                 f"{est['background_load']:.2g} of other work goes on"
                 if est["total_seconds_loaded"] is not None else "") + "; "
              f"peak memory {format_bytes(est['peak_memory_bytes'])}{fits}"
              + (f" of {format_bytes(have)} ({est['memory_source']})" if have else "")
              + f", largest process {format_bytes(est['peak_process_bytes'])}",
              f"cost model: {m['machine']}, {m['created']}, measured at N = {m['n_step']} "
              f"(speed {m['speed']:.3g}x the reference)"]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover - a check of the extrapolation, by hand
    import argparse

    ap = argparse.ArgumentParser(description="the cost model's extrapolation against the "
                                 "kernels timed at larger N")
    ap.add_argument("--sizes", type=int, nargs="+", default=[15, 16], help="log2 N (tiles "
                    f"of the {FIRE_N}-disk packing)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--nb", type=int, default=4)
    args = ap.parse_args()
    import numba

    from granular_sound.jamming.packing import analyse, make_packing
    from granular_sound.operators.contact_operator import build_operator

    model = measure_costs(nb=args.nb, threads=args.threads)
    print(f"# measured in {model.measure_seconds:.1f} s at N = {model.n_step}, "
          f"{args.threads} threads; speed {model.speed:.3g}")
    print("| N | explicit damped (ms) model / timed | record (ms) | CN step (ms) | "
          "factorisation (s) |")
    print("|---|---|---|---|---|")
    numba.set_num_threads(args.threads)
    base = make_packing(FIRE_N, MEASURE_SEED)
    for log2n in args.sizes:
        tiles = (1 << log2n) // FIRE_N
        tx = 1 << (int(math.log2(tiles)) // 2)
        big = base.tiled(tx, tiles // tx)
        op = build_operator(big, analyse(big), reorder=True)
        row = _step_costs(big, op, args.nb, 0.3)
        factor, cn = _implicit_costs(big, op, args.nb, 0.3)
        print(f"| 2^{log2n} | {1e3 * model.explicit_step(op.n, args.nb, 1):.3g} / "
              f"{1e3 * row['damped'] * op.n:.3g} | "
              f"{1e3 * model.explicit_record(op.n, args.nb):.3g} / "
              f"{1e3 * row['record'] * op.n:.3g} | "
              f"{1e3 * model.implicit_step(op.n, args.nb):.3g} / {1e3 * cn:.3g} | "
              f"{model.factorisation(op.n):.3g} / {factor:.3g} |", flush=True)
    for log2n in (18, 21):
        nn = 2**log2n
        print(f"| 2^{log2n} (model only) | {1e3 * model.explicit_step(nn, args.nb, 1):.3g} | "
              f"{1e3 * model.explicit_record(nn, args.nb):.3g} | "
              f"{1e3 * model.implicit_step(nn, args.nb):.3g} | "
              f"{model.factorisation(nn):.3g} |")
