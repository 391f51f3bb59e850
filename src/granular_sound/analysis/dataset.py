"""Analysis of run files: VAFs, spectra, fits and Ioffe-Regel limits in one Dataset.

Pipeline of :func:`analyze_runs` (paper Sec. III):

1. Read and validate every run file (format in docs/FORMATS.md) before any computing:
   readable netCDF, ``format = "granular-sound run"``, ``format_version`` 1, ``complete = 1``,
   no NaN, a uniform time grid from 0. All runs must share the physical setup ``amplitude``,
   ``n``, ``fixed_positions``, ``rattlers_excluded``; the runs averaged in one group must
   also share the record interval and the duration within ``DT_RTOL`` (5 %, relative: the
   default dt of samples of one size differs by ~0.4 % at N = 1024, ~2 % at N = 64;
   different groups, e.g. k blocks, may be sampled differently). Members of a group whose
   grids differ (samples run with their own default dt, say 0.0839 and 0.0836) are averaged
   on the grid of the member that ends first, the others resampled onto it by cubic
   splines, with a :class:`~granular_sound.errors.GranularSoundWarning`; identical grids
   are used as they are. Different packings (``packing_id``) are the sample average and
   are welcome.
   The same mode (packing, eps, pol, k indices) given twice is refused (it would count
   twice). A user fit window must lie inside every group's record.
2. Group members by (eps, pol, |k|), with |k| merged within a relative ``K_RTOL`` = 1e-6
   (a box read back from GSD's float32 moves k by ~1e-8; distinct wave numbers of a box
   differ by at least 1/n_max ~ 1e-3), with a warning when values that are not identical
   (relative 1e-12) are merged. A member is one mode of one run: the ``u_l`` part for
   pol "L", the ``u_t`` part for pol "T". Warnings are also kept in the Dataset's attribute
   ``warnings`` and in the summary's ``warnings`` list.
3. Per group: ensemble VAF, Eq. (5) (ratio of averages, delta-method standard error, see
   :func:`granular_sound.correlations.ensemble_vaf`); spectrum, Eq. (6), on the group's own
   FFT grid; fit of the mean VAF on the group's own times (Eq. 7 or the exact DHO,
   :func:`granular_sound.fitting.fit_vaf`), then mapped from the integrator's discrete
   dynamics back to Eq. (1) (:mod:`granular_sound.analysis.integrator_map`: exact for one
   mode; a group of Crank-Nicolson runs at one step is instead fitted on its VAF mapped
   pole by pole, ``integrator_map.unmap_vaf``, exact for a sum of modes; ``fit_map`` says
   how, ``fit_omega_raw``/``fit_gamma_raw`` keep the raw fit, ``vaf`` the records; off
   with ``integrator_map=False``), and the spectrum's frequency axis likewise
   (``spectrum_map``); phase speed Omega/k, pi Gamma/Omega, Gamma/Omega^3.
4. Per (eps, pol): the IR limit k_IR, Omega_IR of Eq. (8) from the ok fits.

Common axes. ``time`` is the shared grid when all runs have one, else the sorted union of
the grids, each group NaN where it has no record (attr ``time_grid``). ``omega`` is the
groups' FFT grid when they share it, else spacing = the finest group d_omega up to the highest
group Nyquist frequency (at most ``MAX_OMEGA_POINTS`` points); a group spectrum is then
interpolated onto a finer grid or bin-averaged onto a coarser one, NaN above its own Nyquist
frequency (attr ``spectrum_grid``; per group ``spectrum_d_omega``, ``spectrum_nyquist``).

Dataset (dims ``eps``, ``pol``, ``k``, ``time``, ``omega``):

- ``vaf``, ``vaf_stderr`` [eps, pol, k, time]; ``n_members``, ``n_samples``, ``u0_power``,
  ``spectrum_d_omega``, ``spectrum_nyquist`` [eps, pol, k]; ``spectrum`` [eps, pol, k, omega];
- ``fit_omega``, ``fit_gamma``, ``fit_omega_err``, ``fit_gamma_err``, ``fit_corr``,
  ``fit_chi2``, ``fit_rms``, ``fit_n_points``, ``fit_t_min``, ``fit_t_max``, ``fit_ok``,
  ``fit_reason``, ``fit_omega_raw``, ``fit_gamma_raw``, ``fit_map``, ``spectrum_map``,
  ``phase_speed``,
  ``ir_ratio``, ``gamma_over_omega3`` [eps, pol, k];
- ``k_ir``, ``omega_ir``, ``ir_bracketed``, ``ir_k_lo``, ``ir_k_hi``, ``ir_ratio_lo``,
  ``ir_ratio_hi``, ``ir_reason`` [eps, pol].

Groups without members hold NaN, ``n_members = 0`` and ``fit_ok = False``.
Equation numbers follow the paper's LaTeX source, Sec. III: Eq. (5) = eq:VAF, (6) =
eq:spectrum, (7) = eq:damped, (8) = eq:fit_limit (docs/FORMATS.md calls the VAF "Eq. (6)").

Units: k in 1/d0, t in t0, omega, Omega, Gamma in 1/t0, v in d0/t0.
"""

from __future__ import annotations

import contextvars
import dataclasses
import math
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import xarray as xr

from granular_sound.analysis.correlations import SPECTRUM_WINDOWS, ensemble_vaf, power_spectrum
from granular_sound.analysis.fitting import (
    MODELS,
    check_window,
    fit_vaf,
    gamma_over_omega3,
    ioffe_regel,
    ir_ratio,
    phase_speed,
)
from granular_sound.analysis.integrator_map import (
    map_fit,
    map_pole,
    map_spectrum,
    run_scheme,
    unmap_vaf,
)
from granular_sound.dynamics.run_format import RUN_FORMAT
from granular_sound.errors import GranularSoundWarning, InputError
from granular_sound.io.atomic import atomic_path, check_output
from granular_sound.io.values import plain
from granular_sound.resources import analysis_bytes, check_memory
from granular_sound.version import __version__

__all__ = [
    "RUN_FORMAT",
    "ANALYSIS_FORMAT",
    "MATCHING_ATTRS",
    "GROUP_MATCHING_ATTRS",
    "RunRecord",
    "read_run",
    "check_compatible",
    "group_members",
    "analyze_runs",
    "summary_from_dataset",
    "write_netcdf_atomic",
    "K_RTOL",
    "DT_RTOL",
]

RUN_FORMAT_VERSIONS = (1,)
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"  # netCDF4 is HDF5
ANALYSIS_FORMAT = "granular-sound analysis"
#: Attributes of the physical setup that must agree between all runs analysed together.
MATCHING_ATTRS = ("amplitude", "n", "fixed_positions", "rattlers_excluded")
#: Sampling that must agree between the runs averaged together in one (eps, pol, k) group.
GROUP_MATCHING_ATTRS = ("dt",)
#: Most points of the common omega grid; finer group spectra are bin-averaged onto it.
MAX_OMEGA_POINTS = 8192
#: Wave numbers within this relative distance form one group (a warning if not identical).
K_RTOL = 1e-6
#: Record intervals (and durations) of one group's members may differ by this (relative):
#: samples simulated with their own default dt, which follows their own omega_max.
DT_RTOL = 0.05
#: Differences below this (relative) are rounding, merged without a warning.
SAME_RTOL = 1e-12

_MODE_VARS = ("kx", "ky", "k", "k_index_x", "k_index_y", "pol", "direction")
_SERIES_VARS = ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag")
_REQUIRED_ATTRS = (
    "eps",
    "dt",
    "amplitude",
    "n",
    "fixed_positions",
    "rattlers_excluded",
    "packing_id",
    "complete",
)


@dataclass(frozen=True)
class RunRecord:
    """One validated run file in memory.

    Attributes
    ----------
    path : file path; attrs : global attributes (plain Python values).
    time : ``[n_time]`` (t0); k, kx, ky : ``[n_mode]`` (1/d0); k_index : ``[n_mode, 2]``.
    pol, direction : ``[n_mode]`` str ("L"/"T"/"R", "x"/"y").
    u_l, u_t : ``[n_mode, n_time]`` complex u_dot(k, t).k_hat and u_dot(k, t).t_hat (d0/t0).
    u_r : ``[n_mode, n_time]`` complex sum_i theta_dot_i exp(-i k.r_i) (rad/t0) of a run with
        rotations (``dynamics.rotations``), else None.
    """

    path: str
    attrs: dict
    time: np.ndarray
    k: np.ndarray
    kx: np.ndarray
    ky: np.ndarray
    k_index: np.ndarray
    pol: np.ndarray
    direction: np.ndarray
    u_l: np.ndarray
    u_t: np.ndarray
    u_r: np.ndarray | None = None

    def member(self, mode: int) -> np.ndarray:
        """The series of mode ``mode`` that its polarisation selects (u_l for L, u_t for T,
        u_r for R)."""
        if self.pol[mode] == "R":
            return self.u_r[mode]
        return self.u_l[mode] if self.pol[mode] == "L" else self.u_t[mode]


def read_run(path) -> RunRecord:
    """Read and validate one run file (docs/FORMATS.md, "Run file").

    Raises :class:`InputError` when the file is missing, truncated or unreadable, is not a
    run file, has an unsupported format_version, is incomplete (``complete = 0``), lacks a
    variable or attribute, holds NaN, or has a time grid that is not uniform from 0.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(f"run file {path} does not exist; accepted: an existing run file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise InputError(f"cannot read run file {path} ({exc.strerror or exc})") from None
    if head != HDF5_MAGIC:
        what = "it is empty" if not head else "it lacks the HDF5 signature of netCDF4"
        raise InputError(f"cannot read run file {path}: not a netCDF4 (HDF5) file ({what}: "
                         "truncated, corrupt or another format); accepted: a run file "
                         "written by granular-sound simulate")
    try:
        with xr.open_dataset(
            path, engine="h5netcdf", decode_times=False, decode_timedelta=False,
            phony_dims="access",  # a plain HDF5 file (e.g. a packing) opens, then is refused
        ) as ds:
            ds = ds.load()
    except Exception as exc:  # noqa: BLE001 - any failure to parse means "unreadable"
        msg = " ".join(str(exc).split())[:200]
        raise InputError(
            f"cannot read run file {path} ({type(exc).__name__}: {msg}); "
            "accepted: a complete netCDF run file written by granular-sound simulate"
        ) from exc
    attrs = {key: plain(val) for key, val in ds.attrs.items()}
    fmt = attrs.get("format")
    if fmt != RUN_FORMAT:
        raise InputError(
            f"{path} is not a run file (format = {fmt!r}); accepted: format = {RUN_FORMAT!r}"
        )
    ver = attrs.get("format_version")
    if ver not in RUN_FORMAT_VERSIONS:
        raise InputError(f"{path} has format_version = {ver!r}; accepted: {RUN_FORMAT_VERSIONS}")
    for key in _REQUIRED_ATTRS:
        if key not in attrs:
            raise InputError(f"run file {path} lacks the attribute {key!r}")
    # NOTE: written so that NaN and infinity fail ("not (x >= 0)")
    for key, low, strict in (("eps", 0.0, False), ("dt", 0.0, True), ("amplitude", 0.0, True)):
        try:
            val = float(attrs[key])
        except (TypeError, ValueError):
            val = math.nan
        if not (math.isfinite(val) and (val > low if strict else val >= low)):
            raise InputError(f"run file {path} has {key} = {plain(attrs[key])!r}; accepted: a "
                             f"finite number {'>' if strict else '>='} {low:g}")
    if ds.sizes.get("mode", 0) < 1 or ds.sizes.get("time", 0) < 2:
        raise InputError(
            f"run file {path} holds {ds.sizes.get('mode', 0)} modes and "
            f"{ds.sizes.get('time', 0)} records; accepted: >= 1 mode and >= 2 records"
        )
    if int(attrs["complete"]) != 1:
        raise InputError(
            f"run file {path} is incomplete (complete = {attrs['complete']}, steps_done = "
            f"{attrs.get('steps_done')}); accepted: finished runs with complete = 1"
        )
    for var in _MODE_VARS + _SERIES_VARS + ("time",):
        if var not in ds.variables:
            raise InputError(f"run file {path} lacks the variable {var!r}")
    for var in ds.data_vars:
        arr = ds[var].values
        if np.issubdtype(arr.dtype, np.number) and not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            where = ", ".join(f"{d}={int(i)}" for d, i in zip(ds[var].dims, bad, strict=True))
            raise InputError(
                f"run file {path} holds NaN/inf in {var!r} at {where}; accepted: finite records"
            )
    time = np.asarray(ds["time"].values, dtype=np.float64)
    if time.ndim != 1 or time.size < 2 or not np.all(np.isfinite(time)):
        raise InputError(f"run file {path} has a bad time coordinate (need >= 2 finite values)")
    step = np.diff(time)
    if (
        abs(time[0]) > 1e-9 * step.mean()
        or np.any(step <= 0)
        or (np.max(np.abs(step - step.mean())) > 1e-6 * step.mean())
    ):
        raise InputError(
            f"run file {path} has a time grid that is not uniform from 0 "
            f"(t[0] = {time[0]:g}, spacing {step.min():g} .. {step.max():g}); "
            "accepted: t_n = n * dt * sample_every"
        )
    pol = np.asarray([str(plain(p)) for p in ds["pol"].values])
    bad_pol = sorted(set(pol) - {"L", "T", "R"})
    if bad_pol:
        raise InputError(f"run file {path} has pol = {bad_pol[0]!r}; accepted: 'L', 'T' or "
                         "'R' (rotational, runs with rotations)")
    u_r = None
    if "u_r_real" in ds.variables and "u_r_imag" in ds.variables:
        u_r = ds["u_r_real"].values + 1j * ds["u_r_imag"].values
    elif "R" in pol:
        raise InputError(f"run file {path} has pol = 'R' but no rotational records (u_r_real, "
                         "u_r_imag): a frictionless run has no rotational degrees of freedom; "
                         "accepted: 'L' or 'T' there, 'R' in runs with rotations")
    u_l = ds["u_l_real"].values + 1j * ds["u_l_imag"].values
    u_t = ds["u_t_real"].values + 1j * ds["u_t_imag"].values
    for var in _SERIES_VARS:
        if ds[var].dims != ("mode", "time"):
            raise InputError(
                f"run file {path}: {var!r} has dims {ds[var].dims}; accepted: ('mode', 'time')"
            )
    rec = RunRecord(
        path=path,
        attrs=attrs,
        time=time,
        k=np.asarray(ds["k"].values, dtype=np.float64),
        kx=np.asarray(ds["kx"].values, dtype=np.float64),
        ky=np.asarray(ds["ky"].values, dtype=np.float64),
        k_index=np.column_stack(
            [ds["k_index_x"].values.astype(np.int64), ds["k_index_y"].values.astype(np.int64)]
        ),
        pol=pol,
        direction=np.asarray([str(plain(d)) for d in ds["direction"].values]),
        u_l=u_l,
        u_t=u_t,
        u_r=u_r,
    )
    for m in range(rec.k.size):
        if abs(rec.member(m)[0]) == 0.0:
            raise InputError(
                f"run file {path}: mode {m} (pol {rec.pol[m]}, k = {rec.k[m]:g}) has "
                "u(k, 0) = 0, so its VAF cannot be normalised"
            )
    return rec


def _same(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    try:
        fa, fb = float(a), float(b)
    except (TypeError, ValueError):
        return a == b
    return fa == fb or abs(fa - fb) <= 1e-12 * max(abs(fa), abs(fb))


def check_compatible(runs: list[RunRecord]) -> None:
    """Refuse runs that cannot be analysed together (raises :class:`InputError`).

    Every run must agree with the first on each of :data:`MATCHING_ATTRS` (the physical
    setup). Different ``packing_id`` are fine (they are the samples of the average). The same
    member (packing_id, eps, pol, k_index_x, k_index_y) twice is refused. The sampling
    (``dt`` and the time grid) is checked per group by :func:`check_groups`.
    """
    if not runs:
        raise InputError("no run files given; accepted: one or more run files")
    ref = runs[0]
    for run in runs[1:]:
        # linear runs (no attribute) and nonlinear ones (dynamics.nonlinear) never average
        a, b = ref.attrs.get("dynamics", "linear"), run.attrs.get("dynamics", "linear")
        if a != b:
            raise InputError(
                f"runs differ in their dynamics: {a} in {ref.path} but {b} in {run.path} "
                "(a nonlinear run's VAF depends on its amplitude); accepted: runs of one "
                "kind, analysed apart")
        for key in ("kt", "etat"):  # runs with rotations (dynamics.rotations); absent: 0
            a, b = ref.attrs.get(key, 0.0), run.attrs.get(key, 0.0)
            if not _same(a, b):
                raise InputError(
                    f"runs differ in {key}: {key} = {a!r} in {ref.path} but {b!r} in "
                    f"{run.path} (a run with rotations cannot join frictionless ones or "
                    f"another {key}); accepted: the same {key} for all runs")
        for key in MATCHING_ATTRS:
            if not _same(run.attrs[key], ref.attrs[key]):
                raise InputError(
                    f"runs differ in {key}: {key} = {ref.attrs[key]!r} in {ref.path} but "
                    f"{run.attrs[key]!r} in {run.path}; accepted: the same {key} for all runs"
                )
    seen: dict[tuple, str] = {}
    for run in runs:
        for m in range(run.k.size):
            key = (
                str(run.attrs["packing_id"]),
                float(run.attrs["eps"]),
                run.pol[m],
                int(run.k_index[m, 0]),
                int(run.k_index[m, 1]),
            )
            if key in seen:
                raise InputError(
                    f"duplicate member: packing_id {key[0]}, eps = {key[1]:g}, pol {key[2]}, "
                    f"k index ({key[3]}, {key[4]}) appears in {seen[key]} and {run.path}; "
                    "accepted: each mode of each packing once"
                )
            seen[key] = f"{run.path} (mode {m})"


def _same_grid(a: np.ndarray, b: np.ndarray) -> bool:
    return a.size == b.size and bool(np.allclose(a, b, rtol=0.0, atol=1e-9 * (a[1] - a[0])))


def _group_label(eps, pols, kc, key) -> str:
    ie, ip, ik = key
    return f"eps = {eps[ie]:g}, pol {pols[ip]}, k = {kc[ik]:.6g}"


def _close(a: float, b: float, rtol: float) -> bool:
    return abs(a - b) <= rtol * max(abs(a), abs(b))


def check_groups(runs: list[RunRecord], eps, pols, kc, groups) -> None:
    """Refuse groups whose members were sampled too differently (raises
    :class:`InputError`).

    The runs averaged in one (eps, pol, k) group must agree on :data:`GROUP_MATCHING_ATTRS`
    (``dt``), on the record interval and on the duration within ``DT_RTOL`` (relative; the
    duration also within one record interval); different groups may be sampled differently
    (the Dataset's ``time`` is then the union of the grids, NaN where a group has no record).
    """
    for key, members in sorted(groups.items()):
        ref = runs[members[0][0]]
        for r, _ in members[1:]:
            run = runs[r]
            if run is ref:
                continue
            where = _group_label(eps, pols, kc, key)
            for att in GROUP_MATCHING_ATTRS:
                if not _close(float(run.attrs[att]), float(ref.attrs[att]), DT_RTOL):
                    raise InputError(
                        f"runs differ in {att} within one group ({where}): {att} = "
                        f"{plain(ref.attrs[att])!r} in {ref.path} but "
                        f"{plain(run.attrs[att])!r} in {run.path}; accepted: {att} equal "
                        f"within {DT_RTOL:g} (relative) for runs averaged together"
                    )
            h_ref, h_run = float(ref.time[1] - ref.time[0]), float(run.time[1] - run.time[0])
            end_ref, end_run = float(ref.time[-1]), float(run.time[-1])
            if not (_close(h_ref, h_run, DT_RTOL)
                    and abs(end_ref - end_run) <= DT_RTOL * max(end_ref, end_run)
                    + max(h_ref, h_run)):
                raise InputError(
                    f"runs differ in the time grid (time coordinate) within one group "
                    f"({where}): {ref.path} has {ref.time.size} records of {h_ref:.6g} to t = "
                    f"{end_ref:g}, {run.path} has {run.time.size} of {h_run:.6g} to t = "
                    f"{end_run:g}; accepted: record intervals and durations equal within "
                    f"{DT_RTOL:g} (relative) for runs averaged together"
                )


def _group_series(runs: list[RunRecord], members: list[tuple[int, int]]):
    """(t_g, u [n_members, n_t], resampled run indices): the members of one group on one
    grid. Identical grids are used as they are; otherwise the grid of the member that ends
    first, the others truncated onto it when they share its points, else resampled by
    cubic splines (real and imaginary parts; every grid starts at t = 0)."""
    grids = [runs[r].time for r, _ in members]
    ref = min(range(len(members)), key=lambda i: (float(grids[i][-1]), i))
    t_ref = grids[ref]
    out, resampled = [], []
    for (r, m), g in zip(members, grids, strict=True):
        y = runs[r].member(m)
        if g.size >= t_ref.size and _same_grid(t_ref, g[: t_ref.size]):
            out.append(y[: t_ref.size])
            continue
        from scipy.interpolate import CubicSpline

        y_re = CubicSpline(g, y.real)(t_ref)
        y_im = CubicSpline(g, y.imag)(t_ref)
        out.append(y_re + 1j * y_im)
        resampled.append(r)
    return t_ref, np.stack(out), members[ref][0], sorted(set(resampled))


def _mapped(res, t_g, c, runs: list[RunRecord], members) -> tuple:
    """(fit mapped from the integrator to Eq. (1), how): exact when every member shares one
    scheme and step and the times lie on its grid, else the closed-form pole map at the
    members' mean step (``analysis.integrator_map``)."""
    schemes = {run_scheme(runs[r].attrs) for r, _ in members}
    dts = [float(runs[r].attrs["dt"]) for r, _ in members]
    if not res.ok or schemes == {None}:
        return res, "none"
    if len(schemes) != 1 or None in schemes:
        names = ", ".join(sorted(str(s) for s in schemes))
        _warn(f"a group averages runs of different integrators ({names}):"
              " its fit is not mapped to Eq. (1)")
        return res, "none"
    scheme = schemes.pop()
    dt = float(np.mean(dts))
    if max(dts) - min(dts) <= 1e-12 * dt:
        try:
            return map_fit(res, t_g, c, dt, scheme), "exact"
        except InputError:
            pass
    return map_pole(res, dt, scheme), "pole"


def _unmapped_vaf(t_g, c, runs: list[RunRecord], members):
    """Eq. (1)'s VAF of a group whose members all ran Crank-Nicolson at one step, from its
    records (``integrator_map.unmap_vaf``), or None (other integrators, mixed steps,
    records it cannot decompose: the fit is then mapped by ``_mapped``)."""
    schemes = {run_scheme(runs[r].attrs) for r, _ in members}
    dts = [float(runs[r].attrs["dt"]) for r, _ in members]
    if schemes != {"crank-nicolson"} or max(dts) - min(dts) > 1e-12 * max(dts):
        return None
    try:
        return unmap_vaf(t_g, c, dts[0], "crank-nicolson")
    except InputError:
        return None


def _mapped_spectrum(sp, runs: list[RunRecord], members) -> tuple:
    """(group spectrum with its frequency axis mapped to Eq. (1), how): "axis" when every
    member shares one scheme and step (``integrator_map.map_spectrum``), else unmapped."""
    schemes = {run_scheme(runs[r].attrs) for r, _ in members}
    dts = [float(runs[r].attrs["dt"]) for r, _ in members]
    if len(schemes) != 1 or None in schemes or max(dts) - min(dts) > 1e-12 * max(dts):
        return sp, "none"
    power = map_spectrum(sp.omega, sp.power, dts[0], schemes.pop())
    return dataclasses.replace(sp, power=power), "axis"


def _union_time(grids: list[np.ndarray]) -> np.ndarray:
    """Sorted union of time grids, values within 1e-9 of the finest spacing merged."""
    tol = 1e-9 * min(float(g[1] - g[0]) for g in grids)
    allt = np.sort(np.concatenate(grids))
    keep = np.concatenate([[True], np.diff(allt) > tol])
    return allt[keep]


def _on_common_grid(om_g: np.ndarray, p_g: np.ndarray, om_c: np.ndarray) -> np.ndarray:
    """A group spectrum on the common omega grid: copied when the grids agree, linearly
    interpolated when the common grid is finer, bin-averaged (bins of width d_c centred on
    om_c: the integral of S over the bin divided by d_c) when it is coarser; NaN above the
    group's Nyquist frequency."""
    if om_g.size == om_c.size and np.allclose(om_g, om_c, rtol=1e-12, atol=0.0):
        return p_g.copy()
    out = np.full(om_c.size, np.nan)
    valid = om_c <= om_g[-1] * (1 + 1e-12)
    d_c = om_c[1] - om_c[0]
    interp = np.interp(om_c[valid], om_g, p_g)
    if d_c <= (om_g[1] - om_g[0]) * (1 + 1e-9):
        out[valid] = interp
        return out
    idx = np.floor(om_g / d_c + 0.5).astype(np.int64)
    inside = idx < om_c.size
    sums = np.bincount(idx[inside], weights=p_g[inside], minlength=om_c.size)
    cnt = np.bincount(idx[inside], minlength=om_c.size)
    with np.errstate(invalid="ignore", divide="ignore"):
        # interior bins: (1/d_c) * integral over the bin (sum S_j d_g), which keeps the
        # integrated power; bins cut by 0 or by the group's Nyquist frequency: the mean.
        avg = sums * ((om_g[1] - om_g[0]) / d_c)
        edge = (np.arange(om_c.size) == 0) | (om_c + d_c / 2 > om_g[-1])
        avg[edge] = sums[edge] / cnt[edge]
    avg = avg[valid]
    out[valid] = np.where(cnt[valid] > 0, avg, interp)
    return out


def _cluster(values: np.ndarray, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge sorted neighbours within relative ``rtol``; return centres and labels."""
    order = np.argsort(values, kind="stable")
    labels = np.empty(values.size, dtype=np.int64)
    centres: list[list[float]] = []
    for i in order:
        v = values[i]
        if centres and abs(v - centres[-1][-1]) <= rtol * max(abs(v), abs(centres[-1][-1])):
            centres[-1].append(v)
        else:
            centres.append([v])
        labels[i] = len(centres) - 1
    return np.array([np.mean(c) for c in centres]), labels


def group_members(runs: list[RunRecord], *, k_rtol: float = K_RTOL):
    """Group the modes of all runs by (eps, pol, |k|).

    Returns
    -------
    eps : sorted ``[n_eps]``; pols : sorted list of str; k : sorted ``[n_k]`` (cluster means,
    1/d0); groups : dict ``(i_eps, i_pol, i_k) -> list of (run index, mode index)``.
    """
    all_k = np.concatenate([r.k for r in runs])
    k_centres, k_labels = _cluster(all_k, k_rtol)
    for c in range(k_centres.size):
        ks = all_k[k_labels == c]
        if not _close(float(ks.min()), float(ks.max()), SAME_RTOL):
            _warn(f"wave numbers k = {float(ks.min()):.12g} .. {float(ks.max()):.12g} "
                  f"(relative difference {(ks.max() - ks.min()) / ks.max():.1e}, within "
                  f"k_rtol = {k_rtol:g}) are grouped as one k = {float(k_centres[c]):.10g}")
    eps_centres, eps_labels = _cluster(np.array([float(r.attrs["eps"]) for r in runs]), 1e-12)
    pols = sorted({p for r in runs for p in r.pol})
    groups: dict[tuple[int, int, int], list[tuple[int, int]]] = {}
    offset = 0
    for ir, run in enumerate(runs):
        for m in range(run.k.size):
            key = (int(eps_labels[ir]), pols.index(run.pol[m]), int(k_labels[offset + m]))
            groups.setdefault(key, []).append((ir, m))
        offset += run.k.size
    return eps_centres, pols, k_centres, groups


_NOTES: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("notes",
                                                                         default=None)


def _warn(message: str) -> None:
    """A GranularSoundWarning, also kept for the Dataset of the analysis under way."""
    warnings.warn(message, GranularSoundWarning, stacklevel=3)
    notes = _NOTES.get()
    if notes is not None:
        notes.append(message)


def write_netcdf_atomic(ds: xr.Dataset, out) -> None:
    """Write ``ds`` to ``out`` with h5netcdf atomically (:func:`granular_sound.io.atomic.
    atomic_path`): on failure the temporary file is removed and ``out`` is untouched."""
    with atomic_path(out) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")


def analyze_runs(
    paths: Iterable,
    out=None,
    model: str = "paper",
    t_min: float | None = None,
    t_max: float | None = None,
    *,
    envelope_fraction: float = 0.05,
    pad_factor: int = 1,
    window: str = "none",
    stderr_method: str = "delta",
    overwrite: bool = True,
    integrator_map: bool = True,
) -> tuple[xr.Dataset, dict]:
    """Analyse run files into one Dataset (see the module docstring) and a JSON summary.

    Parameters
    ----------
    paths : run files (str or Path).
    out : optional netCDF path (.nc), written atomically with h5netcdf; refused if it is
        one of the run files, or exists and not ``overwrite``.
    model : "paper" (Eq. 7) or "dho" (exact damped oscillator).
    t_min, t_max : fit window in t0 (default: from 0 to where exp(-Gamma t) falls below
        ``envelope_fraction``, see :mod:`granular_sound.fitting`).
    envelope_fraction : fraction of the default window rule.
    pad_factor, window : zero padding and one-sided taper of the spectra (Eq. 6).
    stderr_method : "delta" (default) or "spread", see ``ensemble_vaf``.

    Every input is validated (model, files, compatibility, window, output folder) before
    any computing; bad input raises :class:`InputError`.

    Returns
    -------
    (dataset, summary) with summary = :func:`summary_from_dataset` (dataset).
    """
    if model not in MODELS:
        raise InputError(f"fit model {model!r} is not known; accepted: {', '.join(MODELS)}")
    if stderr_method not in ("delta", "spread"):
        raise InputError(
            f"stderr method {stderr_method!r} is not known; accepted: 'delta', 'spread'"
        )
    if not (0.0 < float(envelope_fraction) < 1.0):
        raise InputError(
            f"envelope_fraction = {envelope_fraction!r} is not accepted; accepted: 0 < f < 1"
        )
    if window not in SPECTRUM_WINDOWS:
        raise InputError(f"window {window!r} is not known; accepted: {SPECTRUM_WINDOWS}")
    if isinstance(pad_factor, bool) or int(pad_factor) != pad_factor or pad_factor < 1:
        raise InputError(f"pad_factor = {pad_factor!r} is not accepted; accepted: an integer >= 1")
    paths = [str(p) for p in ([paths] if isinstance(paths, str | os.PathLike) else paths)]
    if not paths:
        raise InputError("no run files given; accepted: one or more run files")
    if out is not None:
        check_output(out, overwrite=overwrite, inputs=paths, kind="analysis")
    check_memory(analysis_bytes(sum(os.path.getsize(p) / 8 for p in paths if os.path.isfile(p))),
                 f"the analysis of {len(paths)} run files")
    notes: list[str] = []
    token = _NOTES.set(notes)
    try:
        ds = _analyze(paths, out, model, t_min, t_max, envelope_fraction, pad_factor, window,
                      stderr_method, notes, integrator_map)
    finally:
        _NOTES.reset(token)
    return ds, summary_from_dataset(ds)


def _analyze(paths, out, model, t_min, t_max, envelope_fraction, pad_factor, window,
             stderr_method, notes, integrator_map=True) -> xr.Dataset:
    runs = [read_run(p) for p in paths]
    check_compatible(runs)
    eps, pols, kc, groups = group_members(runs)
    check_groups(runs, eps, pols, kc, groups)
    series = {key: _group_series(runs, members) for key, members in sorted(groups.items())}
    merged: dict[tuple, list] = {}
    for key, (_, _, ref_run, resampled) in series.items():
        if resampled:
            merged.setdefault((ref_run, tuple(resampled)), []).append(key)
    for (ref_run, resampled), keys in merged.items():
        ref = runs[ref_run]
        h = [float(runs[r].time[1] - runs[r].time[0]) for r in (ref_run, *resampled)]
        others = ", ".join(runs[r].path for r in resampled)
        _warn(f"{len(keys)} group(s) average runs sampled differently (record intervals "
              f"{min(h):.6g} .. {max(h):.6g} t0, within {DT_RTOL:g}): on the grid of "
              f"{ref.path} (to t = {float(ref.time[-1]):g}), {others} resampled onto it by "
              "cubic splines")
    for key in sorted(groups):
        t_g = series[key][0]
        try:
            check_window(t_g[0], t_g[-1], t_min, t_max)
        except InputError as exc:
            raise InputError(f"{exc} (group {_group_label(eps, pols, kc, key)})") from None

    # The common time axis: one grid when all groups share it, else the union (NaN padding).
    grids: list[np.ndarray] = []
    for t_g, *_ in series.values():
        if not any(_same_grid(g, t_g) for g in grids):
            grids.append(t_g)
    time = grids[0] if len(grids) == 1 else _union_time(grids)
    tol_t = 1e-9 * float(np.min(np.diff(time)))

    n_e, n_p, n_k, n_t = eps.size, len(pols), kc.size, time.size
    shape = (n_e, n_p, n_k)
    vaf = np.full(shape + (n_t,), np.nan)
    vaf_se = np.full(shape + (n_t,), np.nan)
    n_members = np.zeros(shape, dtype=np.int64)
    n_samples = np.zeros(shape, dtype=np.int64)
    u0_power = np.full(shape, np.nan)
    sp_d_omega = np.full(shape, np.nan)
    sp_nyquist = np.full(shape, np.nan)
    fields = ("omega", "gamma", "omega_err", "gamma_err", "corr", "chi2", "rms", "t_min", "t_max")
    fit = {f: np.full(shape, np.nan) for f in fields}
    fit_raw = {f: np.full(shape, np.nan) for f in ("omega", "gamma")}
    fit_map = np.full(shape, "none", dtype=object)
    spectrum_map = np.full(shape, "none", dtype=object)
    fit_n = np.zeros(shape, dtype=np.int64)
    fit_ok = np.zeros(shape, dtype=bool)
    fit_reason = np.full(shape, "no members", dtype=object)

    group_spectra = {}
    for key, members in sorted(groups.items()):
        t_g, u, _, _ = series[key]
        where = np.searchsorted(time, t_g - tol_t)
        ens = ensemble_vaf(u, method=stderr_method)
        vaf[key + (where,)] = ens.mean
        vaf_se[key + (where,)] = ens.stderr
        n_members[key] = ens.n_members
        n_samples[key] = len({str(runs[r].attrs["packing_id"]) for r, _ in members})
        u0_power[key] = ens.den_mean
        sp = power_spectrum(u, float(t_g[1] - t_g[0]), pad_factor=pad_factor, window=window)
        if integrator_map:
            sp, spectrum_map[key] = _mapped_spectrum(sp, runs, members)
        group_spectra[key] = sp
        sp_d_omega[key], sp_nyquist[key] = sp.d_omega, sp.nyquist
        fit_kw = dict(model=model, t_min=t_min, t_max=t_max,
                      envelope_fraction=envelope_fraction)
        res = fit_vaf(t_g, ens.mean, **fit_kw)
        fit_raw["omega"][key], fit_raw["gamma"][key] = res.omega, res.gamma
        c_eq1 = _unmapped_vaf(t_g, ens.mean, runs, members) if integrator_map else None
        if c_eq1 is not None:
            res, fit_map[key] = fit_vaf(t_g, c_eq1, **fit_kw), "pencil"
        elif integrator_map:
            res, fit_map[key] = _mapped(res, t_g, ens.mean, runs, members)
        for f in fields:
            fit[f][key] = getattr(res, f)
        fit_n[key] = res.n_points
        fit_ok[key] = res.ok
        fit_reason[key] = res.reason

    # The common omega grid: the groups' FFT grid when they share it, else spacing = the
    # finest d_omega up to the highest Nyquist frequency (at most MAX_OMEGA_POINTS points).
    sps = list(group_spectra.values())
    if all(x.omega.size == sps[0].omega.size and x.dt == sps[0].dt for x in sps):
        spec_omega = sps[0].omega
    else:
        d_c = min(x.d_omega for x in sps)
        nyq = max(x.nyquist for x in sps)
        n_om = min(int(np.floor(nyq / d_c + 1e-9)) + 1, MAX_OMEGA_POINTS)
        spec_omega = (
            np.linspace(0.0, nyq, n_om) if n_om == MAX_OMEGA_POINTS else (d_c * np.arange(n_om))
        )
    spectrum = np.full(shape + (spec_omega.size,), np.nan)
    for key, sp in group_spectra.items():
        spectrum[key] = _on_common_grid(sp.omega, sp.power, spec_omega)

    ir_fields = {
        "k_ir": np.full((n_e, n_p), np.nan),
        "omega_ir": np.full((n_e, n_p), np.nan),
        "ir_k_lo": np.full((n_e, n_p), np.nan),
        "ir_k_hi": np.full((n_e, n_p), np.nan),
        "ir_ratio_lo": np.full((n_e, n_p), np.nan),
        "ir_ratio_hi": np.full((n_e, n_p), np.nan),
    }
    ir_bracketed = np.zeros((n_e, n_p), dtype=bool)
    ir_reason = np.full((n_e, n_p), "", dtype=object)
    for ie in range(n_e):
        for ip in range(n_p):
            irr = ioffe_regel(kc, fit["omega"][ie, ip], fit["gamma"][ie, ip], ok=fit_ok[ie, ip])
            ir_fields["k_ir"][ie, ip] = irr.k_ir
            ir_fields["omega_ir"][ie, ip] = irr.omega_ir
            ir_fields["ir_k_lo"][ie, ip] = irr.k_lo
            ir_fields["ir_k_hi"][ie, ip] = irr.k_hi
            ir_fields["ir_ratio_lo"][ie, ip] = irr.ratio_lo
            ir_fields["ir_ratio_hi"][ie, ip] = irr.ratio_hi
            ir_bracketed[ie, ip] = irr.bracketed
            ir_reason[ie, ip] = irr.reason

    d3 = ("eps", "pol", "k")
    k3 = np.broadcast_to(kc, shape)

    def var(dims, data, long_name, units):
        return xr.Variable(dims, data, attrs={"long_name": long_name, "units": units})

    data_vars = {
        "vaf": var(d3 + ("time",), vaf, "normalised VAF C_a(k,t), Eq. (5), ratio of averages", "1"),
        "vaf_stderr": var(d3 + ("time",), vaf_se, f"standard error of vaf ({stderr_method})", "1"),
        "n_members": var(d3, n_members, "members averaged (samples x k directions)", "1"),
        "n_samples": var(d3, n_samples, "distinct packings (packing_id) averaged", "1"),
        "u0_power": var(d3, u0_power, "<|u_a(k,0)|^2>, denominator of Eq. (5)", "(d0/t0)^2"),
        "spectrum": var(
            d3 + ("omega",),
            spectrum,
            "S_a(k,omega), Eq. (6), one-sided DTFT",
            "(d0/t0)^2 t0^2",
        ),
        "spectrum_d_omega": var(d3, sp_d_omega, "own FFT grid spacing 2 pi/(n_fft dt)", "1/t0"),
        "spectrum_nyquist": var(d3, sp_nyquist, "own Nyquist frequency pi/dt", "1/t0"),
        "fit_omega": var(d3, fit["omega"], "Omega_a(k) of Eq. (1), fit mapped (fit_map)", "1/t0"),
        "fit_gamma": var(d3, fit["gamma"], "Gamma_a(k) of Eq. (1), fit mapped (fit_map)", "1/t0"),
        "fit_omega_raw": var(d3, fit_raw["omega"], "fitted Omega of the records (scheme)", "1/t0"),
        "fit_gamma_raw": var(d3, fit_raw["gamma"], "fitted Gamma of the records (scheme)", "1/t0"),
        "fit_map": xr.Variable(d3, fit_map.astype(str), attrs={
            "long_name": "how the fit was mapped from the integrator to Eq. (1): exact "
                         "(refit through the scheme), pole (closed-form pole map), pencil "
                         "(Crank-Nicolson records mapped pole by pole, then fitted) or none"}),
        "spectrum_map": xr.Variable(d3, spectrum_map.astype(str), attrs={
            "long_name": "how the spectrum's frequency axis was mapped from the integrator "
                         "to Eq. (1): axis (integrator_map.map_spectrum) or none"}),
        "fit_omega_err": var(d3, fit["omega_err"], "standard error of fit_omega", "1/t0"),
        "fit_gamma_err": var(d3, fit["gamma_err"], "standard error of fit_gamma", "1/t0"),
        "fit_corr": var(d3, fit["corr"], "correlation of the Omega, Gamma estimates", "1"),
        "fit_chi2": var(d3, fit["chi2"], "residual sum of squares", "1"),
        "fit_rms": var(d3, fit["rms"], "rms residual", "1"),
        "fit_n_points": var(d3, fit_n, "samples in the fit window", "1"),
        "fit_t_min": var(d3, fit["t_min"], "fit window start", "t0"),
        "fit_t_max": var(d3, fit["t_max"], "fit window end", "t0"),
        "fit_ok": var(d3, fit_ok, "fit is trustworthy (see fit_reason)", "1"),
        "fit_reason": xr.Variable(
            d3, fit_reason.astype(str), attrs={"long_name": "why fit_ok is False ('' if ok)"}
        ),
        "phase_speed": var(d3, phase_speed(k3, fit["omega"]), "v_a = Omega_a/k", "d0/t0"),
        "ir_ratio": var(d3, ir_ratio(fit["omega"], fit["gamma"]), "pi Gamma/Omega, Eq. (8)", "1"),
        "gamma_over_omega3": var(
            d3, gamma_over_omega3(fit["omega"], fit["gamma"]), "Gamma/Omega^3", "t0^2"
        ),
        "k_ir": var(("eps", "pol"), ir_fields["k_ir"], "k where pi Gamma/Omega = 1", "1/d0"),
        "omega_ir": var(("eps", "pol"), ir_fields["omega_ir"], "IR limit Omega(k_IR)", "1/t0"),
        "ir_bracketed": var(
            ("eps", "pol"), ir_bracketed, "pi Gamma/Omega crosses 1 within the measured k", "1"
        ),
        "ir_k_lo": var(("eps", "pol"), ir_fields["ir_k_lo"], "bracketing k below k_IR", "1/d0"),
        "ir_k_hi": var(("eps", "pol"), ir_fields["ir_k_hi"], "bracketing k above k_IR", "1/d0"),
        "ir_ratio_lo": var(
            ("eps", "pol"), ir_fields["ir_ratio_lo"], "pi Gamma/Omega at ir_k_lo", "1"
        ),
        "ir_ratio_hi": var(
            ("eps", "pol"), ir_fields["ir_ratio_hi"], "pi Gamma/Omega at ir_k_hi", "1"
        ),
        "ir_reason": xr.Variable(
            ("eps", "pol"),
            ir_reason.astype(str),
            attrs={"long_name": "why not bracketed ('' if clean)"},
        ),
    }
    ref = runs[0].attrs
    attrs = {
        "format": ANALYSIS_FORMAT,
        "format_version": 1,
        "version": __version__,
        "model": model,
        "fit_t_min": float(t_min) if t_min is not None else 0.0,
        "fit_t_max": float(t_max) if t_max is not None else "default",
        "fit_window_rule": (
            "user t_max"
            if t_max is not None
            else f"t_min .. min(record end, ln(1/{envelope_fraction:g})/Gamma), iterated"
        ),
        "envelope_fraction": float(envelope_fraction),
        "vaf_average": "ratio of averages <Re u(t) u*(0)> / <|u(0)|^2>, Eq. (5)",
        "stderr_method": stderr_method,
        "spectrum_window": window,
        "spectrum_rule": sps[0].rule,
        "spectrum_pad_factor": int(pad_factor),
        "spectrum_grid": (
            "common FFT grid"
            if spec_omega is sps[0].omega
            else "groups resampled onto a common grid (interpolated or bin-averaged)"
        ),
        "d_omega": float(spec_omega[1] - spec_omega[0]) if spec_omega.size > 1 else math.nan,
        "nyquist": float(np.nanmax(sp_nyquist)),
        "time_grid": "common" if len(grids) == 1 else f"union of {len(grids)} grids, NaN padded",
        "k_rtol": K_RTOL,
        "dt_rtol": DT_RTOL,
        "warnings": "\n".join(notes),
        "n_runs": len(runs),
        "source_files": "\n".join(paths),
    }
    for key in MATCHING_ATTRS:
        val = ref[key]
        attrs[key] = int(val) if isinstance(val, bool) else val
    ds = xr.Dataset(
        data_vars,
        coords={
            "eps": ("eps", eps, {"long_name": "inelasticity t_d/t0, Eq. (4)", "units": "1"}),
            "pol": ("pol", np.array(pols, dtype=str), {"long_name": "polarisation"}),
            "k": ("k", kc, {"long_name": "wave number |k|", "units": "1/d0"}),
            "time": ("time", time, {"long_name": "time", "units": "t0"}),
            "omega": (
                "omega",
                spec_omega,
                {"long_name": "angular frequency", "units": "1/t0"},
            ),
        },
        attrs=attrs,
    )
    if out is not None:
        write_netcdf_atomic(ds, out)
    return ds


def _num(v):
    """JSON-safe number: Python float/int, None for NaN/inf."""
    v = plain(v)
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int):
        return v
    v = float(v)
    return v if math.isfinite(v) else None


def summary_from_dataset(ds: xr.Dataset) -> dict:
    """JSON-able summary of an analysis Dataset (NaN written as None).

    Keys: ``format``, ``version``, ``model``, ``fit_window``, ``files``,
    ``modes`` (one object per (eps, pol, k) with members: eps, pol, k, omega, gamma,
    omega_err, gamma_err, omega_raw, gamma_raw, fit_map, v, ir_ratio, model, ok, reason,
    n_members, n_samples, t_min, t_max,
    gamma_over_omega3) and ``ir`` (one per (eps, pol): eps, pol, k_ir, omega_ir, bracketed,
    k_lo, k_hi, ratio_lo, ratio_hi, reason).
    """
    model = str(ds.attrs.get("model"))
    modes, irs = [], []
    pols = [str(p) for p in ds["pol"].values]
    for ie, e in enumerate(ds["eps"].values):
        for ip, p in enumerate(pols):
            for ik, k in enumerate(ds["k"].values):
                idx = (ie, ip, ik)
                if int(ds["n_members"].values[idx]) == 0:
                    continue

                def g(name, idx=idx):
                    return _num(ds[name].values[idx])

                modes.append(
                    {
                        "eps": _num(e),
                        "pol": p,
                        "k": _num(k),
                        "omega": g("fit_omega"),
                        "gamma": g("fit_gamma"),
                        "omega_err": g("fit_omega_err"),
                        "omega_raw": g("fit_omega_raw"),
                        "gamma_raw": g("fit_gamma_raw"),
                        "fit_map": str(ds["fit_map"].values[idx]) if "fit_map" in ds else "none",
                        "gamma_err": g("fit_gamma_err"),
                        "v": g("phase_speed"),
                        "ir_ratio": g("ir_ratio"),
                        "model": model,
                        "ok": bool(ds["fit_ok"].values[idx]),
                        "reason": str(ds["fit_reason"].values[idx]),
                        "n_members": g("n_members"),
                        "n_samples": g("n_samples"),
                        "t_min": g("fit_t_min"),
                        "t_max": g("fit_t_max"),
                        "gamma_over_omega3": g("gamma_over_omega3"),
                    }
                )
            if int(ds["n_members"].values[ie, ip].sum()) == 0:
                continue
            irs.append(
                {
                    "eps": _num(e),
                    "pol": p,
                    "k_ir": _num(ds["k_ir"].values[ie, ip]),
                    "omega_ir": _num(ds["omega_ir"].values[ie, ip]),
                    "bracketed": bool(ds["ir_bracketed"].values[ie, ip]),
                    "k_lo": _num(ds["ir_k_lo"].values[ie, ip]),
                    "k_hi": _num(ds["ir_k_hi"].values[ie, ip]),
                    "ratio_lo": _num(ds["ir_ratio_lo"].values[ie, ip]),
                    "ratio_hi": _num(ds["ir_ratio_hi"].values[ie, ip]),
                    "reason": str(ds["ir_reason"].values[ie, ip]),
                }
            )
    files = str(ds.attrs.get("source_files", ""))
    return {
        "format": ANALYSIS_FORMAT + " summary",
        "version": str(ds.attrs.get("version")),
        "model": model,
        "fit_window": {
            "t_min": _num(ds.attrs.get("fit_t_min")),
            "t_max": ds.attrs.get("fit_t_max")
            if isinstance(ds.attrs.get("fit_t_max"), str)
            else _num(ds.attrs.get("fit_t_max")),
            "rule": str(ds.attrs.get("fit_window_rule")),
        },
        "files": files.split("\n") if files else [],
        "warnings": [w for w in str(ds.attrs.get("warnings", "")).split("\n") if w],
        "modes": modes,
        "ir": irs,
    }
