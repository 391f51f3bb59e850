"""Amplitude scans: where the linear theory of Eq. (1) stops holding.

For one wave index n, polarisation and eps, and each amplitude |A| of a list, a linear run
of Eq. (1) (``dynamics.simulation.simulate``, r_i(t) in the Fourier transform) and a
nonlinear run of the full contact law (``dynamics.nonlinear.simulate_nonlinear``) start
from the same standing waves on each packing, one run file per (packing, |A|, kind) holding
every direction of k as its own trajectory. Each (packing, direction) is fitted on its own
(``analysis.dataset.analyze_runs`` on that one mode: Omega and Gamma of Eq. (7), mapped to
Eq. (1)), never averaged over directions or packings before the fit. A *run* below is one
(packing, direction); n_run = n_packings x n_directions.

Per run and amplitude the relative changes

    dOmega/Omega = Omega_nl / Omega_lin - 1,   dGamma/Gamma = Gamma_nl / Gamma_lin - 1

compare the nonlinear fit with the linear fit of the same run (the same packing, direction,
|A| and time grid, so the difference is that of the force law alone), and the changed
fraction is the largest number of the contacts of t = 0 that are open, plus the pairs in
contact that were not, over the records, over the number of contacts at t = 0. Per
amplitude the table gives the mean over the runs with finite values, its standard error
std / sqrt(n) (sample std, ddof = 1; NaN for n < 2) and the departure |mean|; the
amplitudes where Omega or Gamma departs by 1 % and 10 % are interpolated on the mean curve
in log |A| - log departure between the bracketing amplitudes (:func:`departure_amplitude`).

The default duration of a packing's runs is ``PERIODS`` periods of its wave's carried
frequency (``dynamics.implicit.carried_frequency`` over all directions), to 3 significant
digits: each packing gets its own t_max, shared by its linear and nonlinear runs.

Units: |A| in d0/t0, t in t0, Omega and Gamma in 1/t0; the relative changes and fractions
are dimensionless.
"""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from granular_sound.errors import InputError
from granular_sound.version import __version__

DEFAULT_AMPLITUDES = (1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
LEVELS = (0.01, 0.1)
PERIODS = 20.0
"""Default duration: this many periods of the wave's carried frequency (the rms frequency
of the initial velocities over the normal modes, ``implicit.carried_frequency``)."""

#: Columns of the table (docs/FORMATS.md, "Amplitude scan"), in order.
TABLE_COLUMNS = (
    "amplitude", "omega_linear", "omega_nonlinear", "omega_departure",
    "gamma_linear", "gamma_nonlinear", "gamma_departure", "changed_fraction",
    "contacts_initial", "fits_ok",
    "omega_change", "omega_change_stderr", "gamma_change", "gamma_change_stderr",
    "changed_fraction_stderr", "n_runs",
)


# ----------------------------------------------------------------------- statistics
def mean_stderr(values, axis: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, standard error, n) of ``values`` along ``axis`` over the finite entries.

    The standard error is the sample standard deviation (ddof = 1) over sqrt(n); it is NaN
    where n < 2, and the mean is NaN where n = 0. Shapes: ``values`` [..., n_run] (for the
    default axis) gives three arrays [...] (n as int).
    """
    v = np.moveaxis(np.asarray(values, dtype=float), axis, -1)
    ok = np.isfinite(v)
    n = ok.sum(axis=-1)
    z = np.where(ok, v, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, z.sum(axis=-1) / np.maximum(n, 1), np.nan)
        dev = np.where(ok, v - mean[..., None], 0.0)
        var = (dev**2).sum(axis=-1) / np.maximum(n - 1, 1)
        se = np.where(n >= 2, np.sqrt(var) / np.sqrt(np.maximum(n, 1)), np.nan)
    return mean, se, n


def relative_change(nonlinear, linear) -> np.ndarray:
    """X_nl / X_lin - 1 elementwise (any equal shapes; NaN where either is NaN or
    X_lin = 0)."""
    nl = np.asarray(nonlinear, dtype=float)
    lin = np.asarray(linear, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(lin != 0, nl / np.where(lin != 0, lin, 1.0) - 1.0, np.nan)


def departure_amplitude(amplitudes, departures, level: float):
    """(|A| where the departure first reaches ``level``, how): interpolated linearly in
    log |A| and log departure between the last amplitude below and the first at or above
    ("interpolated"); the smallest amplitude when it is already there ("at or below");
    None when no amplitude reaches it ("not reached"). NaN departures (failed fits) are
    skipped. ``amplitudes`` [n_amp] increasing (d0/t0), ``departures`` [n_amp]."""
    a = np.asarray(amplitudes, dtype=float)
    d = np.asarray(departures, dtype=float)
    ok = np.isfinite(d)
    a, d = a[ok], d[ok]
    hit = np.flatnonzero(d >= level)
    if len(hit) == 0:
        return None, "not reached"
    i = int(hit[0])
    if i == 0:
        return float(a[0]), "at or below"
    lo_a, hi_a, lo_d, hi_d = a[i - 1], a[i], d[i - 1], d[i]
    if lo_d <= 0:
        return float(hi_a), "at or below"
    f = (math.log(level) - math.log(lo_d)) / (math.log(hi_d) - math.log(lo_d))
    return float(math.exp(math.log(lo_a) + f * (math.log(hi_a) - math.log(lo_a)))), \
        "interpolated"


def describe_departure(a: float | None, how: str) -> str:
    """A departure amplitude as the table and the report show it: "2.8e-03" style to two
    digits, "<= a" when already reached at the smallest amplitude, "not reached"."""
    if a is None:
        return "not reached"
    return f"{a:.2g}" if how == "interpolated" else f"<= {a:.2g}"


# ----------------------------------------------------------------------- the result
@dataclass
class AmplitudeScan:
    """An amplitude scan (module docstring). Shapes: n_amp amplitudes, n_run runs.

    Attributes
    ----------
    amplitudes : [n_amp] increasing |A| (d0/t0).
    runs : [n_run] (packing index, direction) of each run, packing slowest.
    omega_linear, omega_nonlinear, gamma_linear, gamma_nonlinear : [n_amp, n_run] the fits
        (1/t0; NaN where a fit failed).
    fits_ok : [n_amp, n_run] bool, both fits valid.
    changed_fraction : [n_amp, n_run] the changed fraction of each nonlinear run.
    contacts_initial : [n_run] contacts at t = 0 of the run's packing (``n_contacts_initial``).
    packings : [n_packing] dicts: ``path``, ``packing_id``, ``n``, ``t_max`` (t0),
        ``run_dir`` (the folder of its run files).
    parameters : what was asked (k_index, pol, eps, directions, amplitudes, t_max, periods).
    """

    amplitudes: np.ndarray
    runs: list[tuple[int, str]]
    omega_linear: np.ndarray
    omega_nonlinear: np.ndarray
    gamma_linear: np.ndarray
    gamma_nonlinear: np.ndarray
    fits_ok: np.ndarray
    changed_fraction: np.ndarray
    contacts_initial: np.ndarray
    packings: list[dict] = field(default_factory=list)
    parameters: dict = field(default_factory=dict)

    @property
    def omega_change(self) -> np.ndarray:
        """[n_amp, n_run] Omega_nl / Omega_lin - 1 of each run."""
        return relative_change(self.omega_nonlinear, self.omega_linear)

    @property
    def gamma_change(self) -> np.ndarray:
        """[n_amp, n_run] Gamma_nl / Gamma_lin - 1 of each run."""
        return relative_change(self.gamma_nonlinear, self.gamma_linear)

    def summary(self) -> dict[str, np.ndarray]:
        """Per amplitude ([n_amp] arrays): the table's columns (``TABLE_COLUMNS``)."""
        return aggregate(self.amplitudes, self.omega_linear, self.omega_nonlinear,
                         self.gamma_linear, self.gamma_nonlinear, self.changed_fraction,
                         self.fits_ok, self.contacts_initial)

    def rows(self) -> list[dict]:
        """The table: one dict per amplitude, keys ``TABLE_COLUMNS``."""
        s = self.summary()
        out = []
        for i in range(len(self.amplitudes)):
            row = {}
            for key in TABLE_COLUMNS:
                v = s[key][i]
                row[key] = int(v) if key in ("fits_ok", "n_runs") else float(v)
            if float(row["contacts_initial"]).is_integer():
                row["contacts_initial"] = int(row["contacts_initial"])
            out.append(row)
        return out

    def departures(self, levels: Sequence[float] = LEVELS) -> dict:
        """{(\"omega\" | \"gamma\", level): (|A| or None, how)} on the mean curve
        (:func:`departure_amplitude` of the ``*_departure`` columns)."""
        s = self.summary()
        return {(key, level): departure_amplitude(self.amplitudes, s[f"{key}_departure"], level)
                for key in ("omega", "gamma") for level in levels}

    def title(self) -> str:
        """One line: packings, wave, eps and duration."""
        p = self.parameters
        names = (Path(self.packings[0]["path"]).name if len(self.packings) == 1
                 else f"{len(self.packings)} packings")
        t = sorted({pk["t_max"] for pk in self.packings})
        shown = f"{t[0]:g}" if len(t) == 1 else f"{t[0]:g}..{t[-1]:g}"
        return (f"{names}: k index {p['k_index']} ({p['pol']}, {'+'.join(p['directions'])}), "
                f"eps = {p['eps']:g}, t <= {shown}")

    def metadata(self) -> dict:
        """What the outputs record: version, parameters, packings, runs, per-run fits and
        the departure amplitudes (JSON-ready)."""
        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        per_run = []
        for j, (ip, d) in enumerate(self.runs):
            per_run.append({
                "packing": self.packings[ip]["path"], "direction": d,
                "contacts_initial": int(self.contacts_initial[j]),
                "omega_linear": [num(x) for x in self.omega_linear[:, j]],
                "omega_nonlinear": [num(x) for x in self.omega_nonlinear[:, j]],
                "gamma_linear": [num(x) for x in self.gamma_linear[:, j]],
                "gamma_nonlinear": [num(x) for x in self.gamma_nonlinear[:, j]],
                "changed_fraction": [num(x) for x in self.changed_fraction[:, j]],
                "fits_ok": [bool(x) for x in self.fits_ok[:, j]],
            })
        marks = {f"{key}_{100 * level:g}%": {"amplitude": a, "how": how}
                 for (key, level), (a, how) in self.departures().items()}
        return {
            "format": "granular-sound amplitude scan", "version": __version__,
            "created": datetime.datetime.now(datetime.UTC).isoformat(
                timespec="seconds"),
            "parameters": dict(self.parameters),
            "packings": [dict(p) for p in self.packings],
            "amplitudes": [float(a) for a in self.amplitudes],
            "runs": per_run,
            "departure_amplitudes": marks,
            "units": "amplitude in d0/t0, t_max in t0, omega and gamma in 1/t0",
        }


def aggregate(amplitudes, omega_linear, omega_nonlinear, gamma_linear, gamma_nonlinear,
              changed_fraction, fits_ok=None, contacts_initial=None) -> dict[str, np.ndarray]:
    """The table's columns from per-run values.

    Inputs [n_amp, n_run] (``amplitudes`` [n_amp] in d0/t0, Omega and Gamma in 1/t0,
    ``fits_ok`` bool, ``contacts_initial`` [n_run]). Returns {column: [n_amp] array}:
    ``*_linear``/``*_nonlinear`` the mean fits over the runs, ``*_change`` the mean of
    X_nl/X_lin - 1 and ``*_change_stderr`` its standard error (:func:`mean_stderr`),
    ``*_departure`` = |``*_change``|, ``changed_fraction`` (and ``_stderr``) the mean
    changed fraction, ``contacts_initial`` the mean over runs, ``fits_ok`` 1 where every
    run's fits are valid, ``n_runs`` the runs with finite Omega and Gamma changes.
    """
    amps = np.asarray(amplitudes, dtype=float)
    arrays = [np.atleast_2d(np.asarray(x, dtype=float)) for x in
              (omega_linear, omega_nonlinear, gamma_linear, gamma_nonlinear, changed_fraction)]
    shape = arrays[0].shape
    if any(a.shape != shape for a in arrays) or shape[0] != amps.size:
        raise InputError(f"aggregate: per-run arrays must all be [n_amp = {amps.size}, n_run]; "
                         f"got {[a.shape for a in arrays]}")
    om_l, om_n, ga_l, ga_n, frac = arrays
    d_om, d_ga = relative_change(om_n, om_l), relative_change(ga_n, ga_l)
    out: dict[str, np.ndarray] = {"amplitude": amps}
    for key, lin, nl, dx in (("omega", om_l, om_n, d_om), ("gamma", ga_l, ga_n, d_ga)):
        out[f"{key}_linear"] = mean_stderr(lin)[0]
        out[f"{key}_nonlinear"] = mean_stderr(nl)[0]
        m, se, _ = mean_stderr(dx)
        out[f"{key}_change"], out[f"{key}_change_stderr"] = m, se
        out[f"{key}_departure"] = np.abs(m)
    out["changed_fraction"], out["changed_fraction_stderr"], _ = mean_stderr(frac)
    ci = (np.full(shape[1], np.nan) if contacts_initial is None
          else np.asarray(contacts_initial, dtype=float))
    out["contacts_initial"] = np.full(amps.size, float(np.mean(ci)) if ci.size else np.nan)
    ok = (np.ones(shape, bool) if fits_ok is None
          else np.asarray(fits_ok, dtype=bool).reshape(shape))
    out["fits_ok"] = ok.all(axis=1).astype(int)
    out["n_runs"] = (np.isfinite(d_om) & np.isfinite(d_ga)).sum(axis=1)
    return out


# ----------------------------------------------------------------------- checks
def check_amplitudes(amplitudes: Iterable) -> list[float]:
    """The amplitudes |A| (d0/t0) sorted; InputError if none, one not a finite number > 0
    ("amplitude = ...: must be a finite number > 0") or one given twice."""
    from granular_sound.dynamics.nonlinear import validate_amplitude

    amps = [validate_amplitude(a) for a in amplitudes]
    if not amps:
        raise InputError("amplitudes: give at least one amplitude")
    if len(set(amps)) != len(amps):
        raise InputError("amplitudes: an amplitude is given twice")
    return sorted(amps)


def check_packing_paths(packings: Iterable) -> list[Path]:
    """The packing files as Paths; InputError if none, one missing or one given twice."""
    paths = [Path(p) for p in ([packings] if isinstance(packings, str | os.PathLike)
                               else packings)]
    if not paths:
        raise InputError("packings: give at least one packing file")
    for p in paths:
        if not p.is_file():
            raise InputError(f"packing {str(p)!r} does not exist (or is not a file)")
    for i, p in enumerate(paths):
        for q in paths[:i]:
            if os.path.samefile(p, q):
                raise InputError(f"packing {str(p)!r} is given twice (as {str(q)!r}): give "
                                 "each packing once")
    return paths


def run_dirs(out_dir: Path, n_packings: int) -> list[Path]:
    """The folder of each packing's run files: ``out_dir`` itself for one packing, else
    ``out_dir/p0``, ``out_dir/p1``, ... in the order given."""
    out_dir = Path(out_dir)
    return [out_dir] if n_packings == 1 else [out_dir / f"p{i}" for i in range(n_packings)]


def run_paths(run_dir: Path, amplitude: float) -> tuple[Path, Path]:
    """(linear, nonlinear) run files of one packing at |A| = ``amplitude``:
    ``linear_A1.000e-03.nc``, ``nonlinear_A1.000e-03.nc``."""
    tag = f"{amplitude:.3e}".replace("+", "")
    return Path(run_dir) / f"linear_A{tag}.nc", Path(run_dir) / f"nonlinear_A{tag}.nc"


# ----------------------------------------------------------------------- fits
#: The variables of a run file that its fit reads (``analysis.dataset.read_run``): a
#: one-mode copy for a fit holds only these (with every attribute).
FIT_VARIABLES = ("kx", "ky", "k", "k_index_x", "k_index_y", "pol", "direction",
                 "u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "u_r_real", "u_r_imag")


def fit_run_modes(path) -> list[dict]:
    """Fit every mode of one run file on its own: a list over the file's modes of
    {``direction``, ``omega``, ``gamma`` (1/t0, NaN if no fit), ``ok``}. A file of several
    modes is fitted through one-mode copies in a temporary folder (removed after)."""
    import xarray as xr

    from granular_sound.analysis.dataset import analyze_runs

    def one(p) -> dict:
        _, summary = analyze_runs([p], overwrite=True)
        (m,) = summary["modes"]
        return {"omega": float(m["omega"]) if m["omega"] is not None else math.nan,
                "gamma": float(m["gamma"]) if m["gamma"] is not None else math.nan,
                "ok": bool(m["ok"])}

    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    dirs = [str(d.item() if hasattr(d, "item") else d) for d in ds["direction"].values]
    if len(dirs) == 1:
        return [{"direction": dirs[0], **one(path)}]
    out = []
    with tempfile.TemporaryDirectory(prefix="gs-scan-") as tmp:
        for i, d in enumerate(dirs):
            p = Path(tmp) / f"mode{i}.nc"
            ds[[v for v in FIT_VARIABLES if v in ds.variables]].isel(mode=[i]).to_netcdf(
                p, engine="h5netcdf")
            out.append({"direction": d, **one(p)})
    return out


def changed_fractions(run) -> np.ndarray:
    """[n_mode] the changed fraction of each mode of a nonlinear run (Dataset): the largest
    ``contacts_opened + contacts_closed`` [mode, time] over the records, over
    ``n_contacts_initial``."""
    n0 = max(int(run.attrs["n_contacts_initial"]), 1)
    changed = run["contacts_opened"].values + run["contacts_closed"].values
    return changed.max(axis=1) / n0


# ----------------------------------------------------------------------- the scan
def default_t_max(packing, state, modes) -> float:
    """``PERIODS`` periods of the carried frequency of the block ``modes`` in this packing,
    to 3 significant digits (t0)."""
    from granular_sound.dynamics.implicit import carried_frequency
    from granular_sound.dynamics.waves import initial_velocities, mode_block
    from granular_sound.operators.contact_operator import build_operator

    op = build_operator(packing, state, reorder=True)
    k, e = mode_block(packing.box, modes)
    omega_c = carried_frequency(op, initial_velocities(packing.positions[op.active], k, e, 1.0))
    return float(f"{PERIODS * 2 * math.pi / omega_c:.3g}")


def amplitude_scan(
    packings: Sequence[str | os.PathLike],
    k_index: int,
    pol: str,
    eps: float,
    directions: Sequence[str] = ("x", "y"),
    amplitudes: Sequence[float] = DEFAULT_AMPLITUDES,
    *,
    t_max: float | None = None,
    out_dir: str | os.PathLike = "amplitude_scan",
    overwrite: bool = False,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
    before_runs: Callable[[], None] | None = None,
) -> AmplitudeScan:
    """Linear and nonlinear runs over ``amplitudes`` on every packing, each (packing,
    direction) fitted on its own (module docstring).

    Parameters
    ----------
    packings : packing files (package HDF5, GSD or extended XYZ); each is relaxed first if
        out of balance (``io.loading.load_packing``).
    k_index : wave index n >= 1, k = 2 pi n / L.  pol : "L" or "T".
    eps : inelasticity eta_n / sqrt(m k_n) >= 0.  directions : axes of k, "x" and/or "y".
    amplitudes : |A| values (d0/t0), each > 0, none twice (sorted here).
    t_max : duration of every run (t0); default per packing (:func:`default_t_max`).
    out_dir : folder of the run files (created; one packing: its runs in it, several: in
        ``p0``, ``p1``, ... under it). Complete run files of the same run are reused and
        interrupted ones continued, unless ``overwrite``.
    progress, echo : progress bars; a callable told what the runs do.
    before_runs : called once every input is checked and the run folders exist, before
        the first run (where a caller checks its own outputs).

    Every input (the parameters, every packing file, every mode against every box) is
    checked before the first run; bad input raises :class:`InputError`.
    Returns an :class:`AmplitudeScan` (n_run = len(packings) x len(directions)).
    """
    from granular_sound.dynamics.nonlinear import simulate_nonlinear
    from granular_sound.dynamics.simulation import simulate, validate_run_parameters
    from granular_sound.dynamics.waves import check_mode, mode_product
    from granular_sound.io.formats import load_configuration
    from granular_sound.io.loading import load_packing

    say = echo or (lambda _msg: None)
    if pol not in ("L", "T"):
        raise InputError(f"pol = {pol!r}: give one polarisation, L or T")
    amps = check_amplitudes(amplitudes)
    dirs = [str(d) for d in ([directions] if isinstance(directions, str) else directions)]
    modes = mode_product([k_index], [pol], dirs)
    validate_run_parameters(eps, 1.0 if t_max is None else t_max, None, None, amps[0], [])
    paths = check_packing_paths(packings)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"out_dir {str(out_dir)!r} is a file, not a folder")
    configs = []
    for p in paths:
        config = load_configuration(p)
        for m in modes:
            try:
                check_mode(m, config.box, config.n)
            except InputError as exc:
                if len(paths) == 1:
                    raise
                raise InputError(f"{p}: {exc}") from None
        configs.append(config)
    loaded = [load_packing(p, echo=say, configuration=c)
              for p, c in zip(paths, configs, strict=True)]
    ids = [pk.identity for pk, _ in loaded]
    for i, pid in enumerate(ids):
        if pid in ids[:i]:
            raise InputError(f"packing {str(paths[i])!r} is the same packing as "
                             f"{str(paths[ids.index(pid)])!r} (packing_id {pid}): give each "
                             "packing once")
    dirs_of = run_dirs(out_dir, len(paths))
    out_dir.mkdir(parents=False, exist_ok=True)
    for d in dirs_of:
        d.mkdir(exist_ok=True)
    if before_runs is not None:
        before_runs()

    n_amp, n_run = len(amps), len(paths) * len(modes)
    shape = (n_amp, n_run)
    res = {key: np.full(shape, np.nan) for key in
           ("omega_linear", "omega_nonlinear", "gamma_linear", "gamma_nonlinear",
            "changed_fraction")}
    fits_ok = np.zeros(shape, dtype=bool)
    contacts = np.zeros(n_run, dtype=np.int64)
    runs = [(ip, m.direction) for ip in range(len(paths)) for m in modes]
    info = []
    for ip, (path, (pk, state), run_dir) in enumerate(zip(paths, loaded, dirs_of, strict=True)):
        t_run = default_t_max(pk, state, modes) if t_max is None else float(t_max)
        info.append({"path": str(path), "packing_id": pk.identity, "n": int(pk.n),
                     "t_max": t_run, "run_dir": str(run_dir)})
        common = dict(t_max=t_run, progress=progress, packing_path=str(path),
                      overwrite=overwrite, resume=not overwrite, echo=say)
        for ia, a in enumerate(amps):
            lin_path, nl_path = run_paths(run_dir, a)
            simulate(pk, state, eps, modes, amplitude=a, fixed_positions=False, out=lin_path,
                     **common)
            nl = simulate_nonlinear(pk, state, eps, modes, amplitude=a, out=nl_path, **common)
            lin_fit, nl_fit = fit_run_modes(lin_path), fit_run_modes(nl_path)
            frac = changed_fractions(nl)
            for im, m in enumerate(modes):
                j = ip * len(modes) + im
                fl = next(f for f in lin_fit if f["direction"] == m.direction)
                fn = next(f for f in nl_fit if f["direction"] == m.direction)
                res["omega_linear"][ia, j], res["gamma_linear"][ia, j] = fl["omega"], fl["gamma"]
                res["omega_nonlinear"][ia, j], res["gamma_nonlinear"][ia, j] = \
                    fn["omega"], fn["gamma"]
                fits_ok[ia, j] = fl["ok"] and fn["ok"]
                res["changed_fraction"][ia, j] = frac[im]
                contacts[j] = int(nl.attrs["n_contacts_initial"])
    parameters = {"k_index": int(k_index), "pol": pol, "eps": float(eps), "directions": dirs,
                  "amplitudes": amps, "t_max": None if t_max is None else float(t_max),
                  "t_max_rule": (f"{PERIODS:g} periods of the carried frequency, per packing"
                                 if t_max is None else "given"),
                  "out_dir": str(out_dir)}
    return AmplitudeScan(np.asarray(amps), runs, fits_ok=fits_ok, contacts_initial=contacts,
                         packings=info, parameters=parameters, **res)


# ----------------------------------------------------------------------- outputs
def write_table(path, scan: AmplitudeScan) -> None:
    """The table (CSV, header line then one row per amplitude, columns ``TABLE_COLUMNS``),
    written atomically."""
    from granular_sound.io.atomic import atomic_path

    rows = scan.rows()
    with atomic_path(Path(path)) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(TABLE_COLUMNS))
        writer.writeheader()
        writer.writerows(rows)


def metadata_path(table) -> Path:
    """The JSON beside a table that records version, parameters, packings and per-run fits:
    ``amplitude_scan.csv`` -> ``amplitude_scan.json``."""
    return Path(table).with_suffix(".json")


def write_metadata(path, scan: AmplitudeScan, extra: dict | None = None) -> None:
    """``scan.metadata()`` (with ``extra``, e.g. the command line) as JSON, atomically."""
    from granular_sound.io.atomic import atomic_path

    meta = scan.metadata()
    meta.update(extra or {})
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(meta, indent=1) + "\n")


def _figure_metadata(fmt: str, scan: AmplitudeScan) -> dict:
    software = f"granular-sound {__version__}"
    desc = json.dumps({"parameters": scan.parameters,
                       "packings": [p["path"] for p in scan.packings]})
    if fmt == "png":
        return {"Software": software, "Title": scan.title(), "Description": desc}
    if fmt == "pdf":
        return {"Creator": software, "Title": scan.title(), "Subject": desc}
    if fmt == "svg":
        return {"Creator": software, "Title": scan.title(), "Description": desc}
    return {}


def write_figure(path, scan: AmplitudeScan) -> None:
    """|dOmega/Omega|, |dGamma/Gamma| and the changed fraction against |A|: the mean over
    the runs with its standard error as error bars (filled: mean change > 0, open: < 0),
    each run's value as a grey dot, the 1 % and 10 % levels and departure amplitudes.
    Format from the suffix (.png, .pdf, .svg); version, parameters and packings in the
    file's metadata and a footnote. Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from granular_sound.io.atomic import atomic_path

    path = Path(path)
    s = scan.summary()
    amp = scan.amplitudes
    marks = scan.departures()
    fig, axes = plt.subplots(3, 1, figsize=(5.0, 7.8), sharex=True)
    panels = ((axes[0], "omega", scan.omega_change, r"$|\Omega_{nl}/\Omega_{lin} - 1|$"),
              (axes[1], "gamma", scan.gamma_change, r"$|\Gamma_{nl}/\Gamma_{lin} - 1|$"))
    for ax, key, per_run, label in panels:
        m, se = s[f"{key}_change"], s[f"{key}_change_stderr"]
        _bars(ax, amp, m, se, per_run, "C3")
        for level in LEVELS:
            ax.axhline(level, color="0.75", lw=0.8, ls=":" if level < 0.05 else "--")
            a = marks[(key, level)][0]
            if a is not None:
                ax.axvline(a, color="0.5", ls=":" if level < 0.05 else "--", lw=1)
                ax.annotate(f"{100 * level:g} %", (a, 0.02), xycoords=("data", "axes fraction"),
                            fontsize=8, color="0.3")
        ax.set_ylabel(label)
    _bars(axes[2], amp, s["changed_fraction"], s["changed_fraction_stderr"],
          scan.changed_fraction, "C0", marker="s")
    axes[2].set_ylabel("contacts changed (fraction)")
    axes[2].set_xlabel(r"$|A|$ ($d_0/t_0$)")
    for ax in axes:
        ax.set_xscale("log")
    n = len(scan.runs)
    axes[0].set_title(scan.title() + f"\nmean ± standard error over {n} run"
                      f"{'s' if n != 1 else ''} (packing x direction)\nfilled: mean > 0, open: "
                      "mean < 0; grey: each run", fontsize=8)
    names = ", ".join(Path(p["path"]).as_posix() for p in scan.packings)
    fig.text(0.01, 0.005, f"granular-sound {__version__}; {names}", fontsize=5, color="0.4",
             ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    fmt = path.suffix.lstrip(".").lower()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=150, metadata=_figure_metadata(fmt, scan))
    plt.close(fig)


def _bars(ax, amp, mean, se, per_run, color, marker="o") -> None:
    """|mean| with its standard error, filled for a positive mean and open for a negative
    one, over each run's |value| in grey (log axis: a bar that reaches 0 runs off the
    bottom, set at a third of the smallest value shown)."""
    amp = np.asarray(amp, dtype=float)
    pr = np.abs(np.asarray(per_run, dtype=float))
    for j in range(pr.shape[1]):
        ax.plot(amp, np.where(pr[:, j] > 0, pr[:, j], np.nan), ".", color="0.7", ms=3,
                zorder=1)
    y = np.abs(np.asarray(mean, dtype=float))
    e = np.where(np.isfinite(se), se, 0.0)
    good = np.isfinite(y) & (y > 0)
    shown = np.concatenate([y[good], (y - e)[good & (y - e > 0)], pr[np.isfinite(pr) & (pr > 0)]])
    if shown.size == 0:
        return
    floor = float(shown.min()) / 3.0
    lo = np.where(y - e > floor, e, y - floor / 10.0)
    for sign, face in ((True, color), (False, "white")):
        sel = good & ((np.asarray(mean) > 0) == sign)
        if sel.any():
            ax.errorbar(amp[sel], y[sel], yerr=[lo[sel], e[sel]], fmt=marker, color=color,
                        mfc=face, ms=5, capsize=3, lw=1, zorder=3)
    ax.set_yscale("log")
    ax.set_ylim(bottom=floor)
