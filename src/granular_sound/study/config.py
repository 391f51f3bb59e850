"""Study configurations: the presets of ``granular-sound reproduce`` and their TOML form.

A study is the paper's whole numerical experiment: ``samples`` packings of ``n`` disks,
their moduli, the dynamics of Eq. (1) for every eps x k index x {L, T} x {x, y}, the
analysis and the figures. Every parameter is validated before any work starts.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from granular_sound.errors import InputError
from granular_sound.jamming.minimizers import MINIMIZERS, resolve_minimizer
from granular_sound.jamming.mixture import bidisperse_diameters, box_for
from granular_sound.resources import (
    MATRIX_BYTES_PER_DISK,
    analysis_bytes,
    check_memory,
    format_bytes,
    moduli_bytes,
    packing_bytes,
    run_bytes,
)

#: Sound speeds (d0/t0) bounding those of the paper's mixture at phi = 0.9 (v_L ~ 0.9,
#: v_T ~ 0.3), used only to estimate a study's records before its moduli are known: a
#: faster L wave means finer sampling, a slower T wave longer runs.
V_L_BOUND = 1.5
V_T_LOWER = 0.2



def _k_indices(n: int, phi: float, count: int, k_max: float = 2.93) -> list[int]:
    """Log-spaced integer wave indices from 1 to the one nearest k = k_max, plus the index
    nearest the paper's k ~ 2.93 of Fig. 2."""
    lx = box_for(bidisperse_diameters(n, 1.4, 0.5), phi).lx
    top = max(1, int(round(k_max * lx / (2 * math.pi))))
    fig2 = int(round(2.93 * lx / (2 * math.pi)))
    idx = np.unique(np.round(np.geomspace(1, top, count)).astype(int))
    return sorted(set(idx.tolist()) | {fig2})


@dataclass
class StudyConfig:
    """All parameters of a study (lengths d0, times t0)."""

    preset: str = "custom"
    n: int = 1024
    samples: int = 2
    seed: int = 0
    phi: float = 0.9
    size_ratio: float = 1.4
    fraction_large: float = 0.5
    tolerance: float = 1e-9
    # FIRE alone (the paper's protocol) or FIRE with a Newton finish (jamming.newton)
    minimizer: str = "auto"
    eps: list[float] = field(default_factory=lambda: [0.0, 0.2, 1.0])
    k_indices: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 14])
    pols: list[str] = field(default_factory=lambda: ["L", "T"])
    dirs: list[str] = field(default_factory=lambda: ["x", "y"])
    amplitude: float = 1e-3
    periods: float = 8.0  # t_max = periods * 2 pi / (v_T k), within [t_min, t_cap]
    t_min: float = 40.0
    t_cap: float = 4000.0
    samples_per_period: int = 40  # of the L mode, sets sample_every
    fixed_positions: bool = False
    dt: float = 0.0  # integrator step (t0); 0: the study's rule (see study.study_timestep)
    backend: str = "numba"  # kernels of FIRE and the dynamics: numba (CPU) or jax (GPU)
    # verlet, crank-nicolson, or auto: per block the cheaper by dynamics.implicit's cost model
    integrator: str = "auto"
    model: str = "paper"
    # frictional disks with rotations (dynamics.rotations): the friction points
    # [k_t / k_n, eta_t / eta_n] the study runs; empty: the paper's frictionless model alone,
    # [0, 0] in the list: the frictionless model as the reference of a friction study
    friction: list[list[float]] = field(default_factory=list)
    # velocity Verlet's steps per period of the carried frequency (accuracy; the analysis
    # maps each fitted pole back exactly, dynamics.simulation.VERLET_STEPS_PER_PERIOD)
    steps_per_period: float = 120.0
    # a rotational (R) wave runs for this many periods of the spin frequency omega_r, at
    # most the t_max of its k (its optical branch oscillates fast and is damped fast)
    rotational_periods: float = 60.0
    # the full contact law, contacts opening and closing (dynamics.nonlinear), with the
    # Verlet skin of its neighbour lists (d0); the Fig. 1 run stays linear
    nonlinear: bool = False
    skin: float = 0.1
    fig1: bool = True  # the N = 2048 snapshot figure (Fig. 1)
    fig1_n: int = 2048
    fig1_k_index: int = 2
    fig1_eps: float = 0.2

    def validate(self, memory: bool = True) -> StudyConfig:
        """Check every parameter (NaN and infinity fail), then (``memory``) that the study's
        largest task and its analysis fit in this machine's memory (:meth:`memory_estimate`);
        raise InputError. Allocates nothing that grows with n."""
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise InputError(msg)

        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            values = v if isinstance(v, list) else [v]
            for x in values:
                if isinstance(x, float) and not math.isfinite(x):
                    raise InputError(f"{f.name} = {v!r}: must be finite")
        need(self.preset in PRESETS or self.preset == "custom",
             f"preset = {self.preset!r}: accepted are {', '.join(PRESETS)} or custom")
        need(isinstance(self.n, int) and not isinstance(self.n, bool) and self.n >= 16,
             f"n = {self.n!r}: must be an integer >= 16")
        need(isinstance(self.samples, int) and self.samples >= 1,
             f"samples = {self.samples!r}: must be an integer >= 1")
        need(isinstance(self.seed, int), f"seed = {self.seed!r}: must be an integer")
        need(0 < self.phi < 1, f"phi = {self.phi!r}: must lie in (0, 1)")
        need(self.size_ratio >= 1, f"size_ratio = {self.size_ratio!r}: must be >= 1")
        need(0 <= self.fraction_large <= 1, f"fraction_large = {self.fraction_large!r}: [0, 1]")
        need(self.tolerance > 0, f"tolerance = {self.tolerance!r}: must be > 0")
        need(self.minimizer in MINIMIZERS, f"minimizer = {self.minimizer!r}: accepted are "
             f"{', '.join(MINIMIZERS)}")
        need(isinstance(self.fig1_n, int) and not isinstance(self.fig1_n, bool)
             and self.fig1_n >= 16, f"fig1_n = {self.fig1_n!r}: must be an integer >= 16")
        need(len(self.eps) > 0 and all(isinstance(e, (int, float)) and e >= 0 for e in self.eps),
             f"eps = {self.eps!r}: must be a non-empty list of numbers >= 0")
        need(len(self.k_indices) > 0
             and all(isinstance(k, int) and not isinstance(k, bool) and k >= 1
                     for k in self.k_indices),
             f"k_indices = {self.k_indices!r}: must be a non-empty list of integers >= 1")
        lx = box_length(self.n, self.phi, self.size_ratio, self.fraction_large)
        nyq = nyquist_index(lx)
        need(max(self.k_indices) <= nyq,
             f"k_indices: {max(self.k_indices)} is beyond the Nyquist index {nyq} of a box "
             f"L = {lx:.4g} (k = 2 pi n / L must stay below pi / d0)")
        need(set(self.pols) <= {"L", "T", "R"} and self.pols and len(set(self.pols)) ==
             len(self.pols), f"pols = {self.pols!r}: accepted are 'L', 'T' and (with a "
             "friction point) 'R', each once")
        need(set(self.dirs) <= {"x", "y"} and self.dirs,
             f"dirs = {self.dirs!r}: accepted are 'x' and 'y'")
        need(self.amplitude > 0, f"amplitude = {self.amplitude!r}: must be > 0")
        need(self.periods > 0 and self.t_min > 0 and self.t_cap >= self.t_min,
             "periods, t_min must be > 0 and t_cap >= t_min")
        need(self.samples_per_period >= 8,
             f"samples_per_period = {self.samples_per_period!r}: must be >= 8")
        need(self.backend in ("numba", "jax"),
             f"backend = {self.backend!r}: accepted backends are numba and jax")
        ran = (resolve_minimizer(self.minimizer, self.n, self.backend)
               if self.minimizer in MINIMIZERS else "")
        need(ran not in ("newton", "domain-fire") or self.backend == "numba",
             f"minimizer = {self.minimizer!r} runs {ran} (N = {self.n}), whose FIRE runs on "
             f"the numba backend only, not backend = {self.backend!r}")
        need(self.dt >= 0, f"dt = {self.dt!r}: must be >= 0 (0: automatic)")
        need(self.integrator in ("verlet", "crank-nicolson", "auto"),
             f"integrator = {self.integrator!r}: accepted are verlet, crank-nicolson, auto")
        need(self.model in ("paper", "dho"), f"model = {self.model!r}: accepted: paper, dho")
        need(isinstance(self.nonlinear, bool),
             f"nonlinear = {self.nonlinear!r}: accepted are true and false")
        need(isinstance(self.skin, (int, float)) and not isinstance(self.skin, bool)
             and 0 < self.skin <= 1, f"skin = {self.skin!r}: must be a number in (0, 1] (d0)")
        if self.nonlinear:
            # NOTE: the nonlinear integrator is explicit, on the CPU, with moving positions
            need(self.integrator in ("verlet", "auto"),
                 f"integrator = {self.integrator!r}: nonlinear = true runs velocity Verlet "
                 "only; accepted: verlet, auto")
            need(self.backend == "numba", f"backend = {self.backend!r}: nonlinear = true "
                 "runs on the numba backend only")
            need(not self.fixed_positions, "fixed_positions = true: nonlinear = true "
                 "transforms at the moving positions r_i(0) + u_i(t) only")
        need(self.fig1_eps >= 0, f"fig1_eps = {self.fig1_eps!r}: must be >= 0")
        need(isinstance(self.steps_per_period, (int, float))
             and not isinstance(self.steps_per_period, bool) and self.steps_per_period >= 8,
             f"steps_per_period = {self.steps_per_period!r}: must be a number >= 8")
        need(isinstance(self.rotational_periods, (int, float))
             and not isinstance(self.rotational_periods, bool) and self.rotational_periods > 0,
             f"rotational_periods = {self.rotational_periods!r}: must be a number > 0")
        self._validate_friction(need)
        if not memory:
            return self
        for what, n in (("n", self.n), ("fig1_n", self.fig1_n if self.fig1 else 0)):
            check_memory(packing_bytes(n), f"{what} = {n}: a packing of {n} disks")
        task, analysis = self.memory_estimate(lx)
        check_memory(task, f"the study's largest task (N = {self.n}, {len(self.pols)} x "
                     f"{len(self.dirs)} modes to t_cap = {self.t_cap:g})")
        check_memory(analysis, f"the study's analysis ({self.samples} samples x "
                     f"{len(self.eps)} eps x {len(self.k_indices)} wave indices)")
        return self

    def _validate_friction(self, need) -> None:
        pts = self.friction
        need(isinstance(pts, list) and all(
            isinstance(p, (list, tuple)) and len(p) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and
                    math.isfinite(x) and x >= 0 for x in p) for p in pts),
             f"friction = {pts!r}: must be a list of [k_t/k_n, eta_t/eta_n] pairs of finite "
             "numbers >= 0 (e.g. [[0.5, 0.5], [1, 0]]; [0, 0]: the frictionless model)")
        keys = [tuple(float(x) for x in p) for p in pts]
        need(len(set(keys)) == len(keys), f"friction = {pts!r}: a point is given twice")
        rotating = [p for p in keys if p != (0.0, 0.0)]
        need(set(self.pols) - {"R"} or (keys and (0.0, 0.0) not in keys),
             f"pols = {self.pols!r}: the frictionless model (no friction points, or [0, 0] "
             "among them) has only L and T waves; accepted: pols with 'L' or 'T'")
        if "R" in self.pols:
            need(any(kt > 0 for kt, _ in rotating),
                 "pols = ['R', ...]: the rotational wave needs a friction point with a "
                 "tangential spring (k_t/k_n > 0; without one a spin only relaxes); "
                 "accepted without one: 'L' and 'T'")
        if not rotating:
            return
        # NOTE: the dynamics with rotations are explicit and linear
        need(not self.nonlinear, "nonlinear = true: the friction points run the linear "
             "dynamics with rotations only; accepted with friction: nonlinear = false")
        need(self.integrator in ("verlet", "auto"), f"integrator = {self.integrator!r}: the "
             "friction points run velocity Verlet; accepted with friction: verlet, auto")

    def friction_points(self) -> list[tuple[float, float]]:
        """The friction points (k_t/k_n, eta_t/eta_n) as float pairs, in the given order."""
        return [(float(a), float(b)) for a, b in self.friction]

    def memory_estimate(self, lx: float | None = None, factorise: bool | None = None
                        ) -> tuple[float, float]:
        """(bytes of the largest task, bytes of the analysis), estimated from the sizes and
        the sampling rule (:func:`block_times`) with sound speeds V_L_BOUND, V_T_LOWER.
        ``factorise``: whether a block holding a Crank-Nicolson factorisation counts (None:
        :meth:`may_factorise`; False: the largest task of every other kind)."""
        if lx is None:
            lx = box_length(self.n, self.phi, self.size_ratio, self.fraction_large)
        nb = len(self.pols) * len(self.dirs)
        c = self.to_dict()
        records = []
        for k in self.k_indices:
            t_max, sample_dt = block_times(c, k, lx, V_L_BOUND, V_T_LOWER)
            records.append(t_max / sample_dt + 1)
        # NOTE: 100_000 = statics.elasticity.DIRECT_MAX_PARTICLES (not imported: scipy)
        run = run_bytes(self.n, nb, max(records))
        if self.may_factorise() if factorise is None else factorise:
            run += factorisation_bytes(self.n)
        task = max(packing_bytes(self.n), moduli_bytes(self.n, self.n <= 100_000), run)
        if self.fig1:
            task = max(task, packing_bytes(self.fig1_n))
        n_time = max(records)
        values = self.samples * len(self.eps) * nb * sum(records) * 8
        analysis = analysis_bytes(values, len(self.eps) * len(self.pols) * len(records),
                                  n_time)
        return task, analysis

    def may_factorise(self) -> bool:
        """Whether a block of this study may run by Crank-Nicolson (``integrator`` auto or
        crank-nicolson, linear dynamics), so that its task holds a sparse factorisation."""
        return self.integrator in ("auto", "crank-nicolson") and not self.nonlinear

    def describe_memory(self) -> str:
        task, analysis = self.memory_estimate()
        return f"largest task ~{format_bytes(task)}, analysis ~{format_bytes(analysis)}"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> StudyConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        d = _legacy_friction(d)
        unknown = set(d) - names
        if unknown:
            raise InputError(f"unknown study parameter(s) {sorted(unknown)}; accepted: "
                             f"{', '.join(sorted(names))}")
        kw = {}
        kinds = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}
        for f in dataclasses.fields(cls):
            if f.name in d:
                v = d[f.name]
                want = kinds.get(str(f.type))
                if want is not None and (not isinstance(v, want) or
                                         (isinstance(v, bool) and bool not in want)):
                    raise InputError(f"{f.name} = {v!r}: must be of type {f.type}")
                if str(f.type).startswith("list") and not isinstance(v, list):
                    raise InputError(f"{f.name} = {v!r}: must be a list")
                if f.name == "eps":
                    if not isinstance(v, list):
                        raise InputError(f"eps = {v!r}: must be a list of numbers")
                    v = [float(x) if isinstance(x, (int, float)) and not isinstance(x, bool)
                         else x for x in v]
                elif f.type in ("float",) and isinstance(v, int) and not isinstance(v, bool):
                    v = float(v)
                kw[f.name] = v
        # NOTE: the parameters only; the memory is checked where the study runs (reproduce)
        return cls(**kw).validate(memory=False)

    @classmethod
    def from_toml(cls, path: str | Path) -> StudyConfig:
        p = Path(path)
        if p.is_dir():
            raise InputError(f"config {str(p)!r} is a folder: give a study TOML file (e.g. "
                             "the config.toml inside a study folder)")
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise InputError(f"config {str(p)!r} does not exist") from None
        except UnicodeDecodeError:
            raise InputError(f"config {str(p)!r} is not a text (TOML) file") from None
        except OSError as exc:
            raise InputError(f"config {str(p)!r} cannot be read ({exc.strerror or exc})") \
                from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"config {str(p)!r} is not valid TOML: {exc}") from None
        return cls.from_dict(data)


def _legacy_friction(d: dict) -> dict:
    """Study files of earlier versions name one friction point by the scalars ``kt`` and
    ``etat``: both 0 (the only accepted value then) is no friction point."""
    if "kt" not in d and "etat" not in d:
        return d
    if "friction" in d:
        raise InputError("give the friction points as friction = [[kt, etat], ...], not "
                         "together with the scalars kt, etat")
    d = dict(d)
    kt, etat = d.pop("kt", 0.0), d.pop("etat", 0.0)
    for name, v in (("kt", kt), ("etat", etat)):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and v >= 0):
            raise InputError(f"{name} = {v!r}: must be a finite number >= 0")
    if kt or etat:
        d["friction"] = [[float(kt), float(etat)]]
    return d


def block_times(cfg: dict, k_index: int, lx: float, v_l: float, v_t: float):
    """(t_max, sample interval) of a block at wave index n: ``periods`` periods of the T
    mode (t_min <= t_max <= t_cap) sampled ``samples_per_period`` times per L period."""
    k = 2 * math.pi * k_index / lx
    t_max = cfg["periods"] * 2 * math.pi / (v_t * k)
    t_max = min(max(t_max, cfg["t_min"]), cfg["t_cap"])
    # never coarser than 1 t0, so spectra reach omega = pi / t0 (above the band top)
    sample_dt = min(2 * math.pi / (v_l * k) / cfg["samples_per_period"], 1.0)
    return t_max, sample_dt


def factorisation_bytes(n: float) -> float:
    """What a Crank-Nicolson block of ``n`` disks holds besides its run (``run_bytes``,
    which counts the packing read and analysed): D and B as CSR and the sparse factor of
    S (``dynamics.implicit.factor_bytes_estimate``). At n = 2^21 (four modes) PROCESS_BYTES
    of the study + run_bytes + this is 11.5 GB; the whole run peaked at 8.6 GB
    (BENCHMARKS.md 6)."""
    from granular_sound.dynamics.implicit import factor_bytes_estimate

    return factor_bytes_estimate(int(n)) + float(n) * MATRIX_BYTES_PER_DISK


def box_length(n: int, phi: float, size_ratio: float = 1.4, fraction_large: float = 0.5
               ) -> float:
    """L of the square box of ``jamming.mixture.box_for(bidisperse_diameters(n, ...), phi)``
    in closed form (no array of n diameters: n may be any size here)."""
    d_small = 2.0 / (1.0 + size_ratio)
    n_large = int(round(n * fraction_large))
    sum_d2 = (n - n_large) * d_small**2 + n_large * (size_ratio * d_small) ** 2
    return math.sqrt(math.pi * sum_d2 / (4.0 * phi))


def nyquist_index(length: float) -> int:
    """Largest wave index n with k = 2 pi n / L <= pi / d0 (half a wave per mean diameter)."""
    return int(math.floor(length / 2.0))


def _preset(name: str, n: int, samples: int, eps: list[float], count: int, **kw) -> StudyConfig:
    return StudyConfig(preset=name, n=n, samples=samples, eps=eps,
                       k_indices=_k_indices(n, 0.9, count), **kw)


PAPER_EPS = [0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0]

PRESETS: dict[str, StudyConfig] = {}
PRESETS["tiny"] = _preset("tiny", 1024, 2, [0.0, 0.2, 1.0], 5, periods=6.0, t_cap=600.0,
                          fig1_n=512)
PRESETS["small"] = _preset("small", 8192, 3, [0.0, 0.1, 0.2, 0.5, 1.0], 11, periods=6.0)
PRESETS["medium"] = _preset("medium", 2**18, 2, PAPER_EPS, 18, t_cap=20000.0)
PRESETS["paper"] = _preset("paper", 2**21, 2, PAPER_EPS, 24, t_cap=40000.0)
#: Frictional disks that rotate (docs/PHYSICS.md): k_t/k_n = 0.25, 0.5, 1 at eta_t/eta_n =
#: 0.5, and eta_t/eta_n = 0, 0.5, 1 at k_t/k_n = 0.5 (the ranges of Saitoh & Mizuno 2023 and
#: Saitoh, Shrivastava & Luding 2018: k_t/k_n of order 1, eta_t of order eta_n), beside the
#: frictionless reference, at a weak and a strong normal damping
FRICTION = [[0.0, 0.0], [0.25, 0.5], [0.5, 0.5], [1.0, 0.5], [0.5, 0.0], [0.5, 1.0]]
PRESETS["friction"] = _preset("friction", 4096, 2, [0.2, 1.0], 6, periods=6.0,
                              friction=FRICTION, pols=["L", "T", "R"], fig1=False,
                              integrator="verlet", steps_per_period=40.0)


def preset(name: str) -> StudyConfig:
    if name not in PRESETS:
        raise InputError(f"preset {name!r}: accepted presets are {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name])
