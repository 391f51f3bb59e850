"""The vibrational density of states D(omega) of a packing's Hessian (m = k_n = 1).

The eigenvalues lambda of D (eqs. A1-A6, rattlers excluded) give the frequencies
omega = sqrt(lambda / m) (1/t0). D(omega) is normalised per mode over the 2n - 2 modes that
remain once the two translations (lambda = 0) are removed:  int_0^inf D(omega) d omega = 1.

- "exact": dense ``eigvalsh`` (small n), a histogram of the 2n - 2 frequencies.
- "kpm": the kernel polynomial method (Weisse et al., Rev. Mod. Phys. 78, 275 (2006)).
  D is mapped to D~ = (D - c)/h with spectrum inside [-1, 1] (upper bound from Lanczos or
  Gershgorin, lower bound slightly below 0), Chebyshev moments
  mu_k = Tr' T_k(D~) / (2n - 2) are estimated with random Rademacher vectors from which the
  translations are projected out (so Tr' excludes the two zero modes exactly), damped with
  the Jackson kernel, and the eigenvalue density rho(lambda) is converted to frequency
  density D(omega) = 2 omega rho(omega^2). The Jackson resolution is ~pi h / M in lambda,
  i.e. ~pi h / (2 M omega) in omega: coarse at low omega unless M (moments) is large.
  The frequency grid ends three Jackson widths above the top of the spectrum.
  The matrix-vector products run through the matrix-free kernel
  (``operators.products.force_block``) on a block of all vectors at once.

With rotations (``kt`` = k_t / k_n given, docs/PHYSICS.md "Frictional disks with
rotations") the spectrum is that of the mass-weighted 3n x 3n Hessian M^-1/2 D M^-1/2,
M = diag(m, m, I_i): eigenvalues omega^2 of D x = omega^2 M x, normalised over its
3n - 2 modes (the two translations removed; k_t > 0, else the n rotations are free). The
products run through ``operators.frictional.frictional_force_block``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from granular_sound.errors import InputError
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import ContactOperator, build_operator
from granular_sound.operators.frictional import (
    RotationalOperator,
    check_friction,
    frictional_force_block,
    frictional_matrices,
    mass_weighted,
    rotational_operator,
)
from granular_sound.operators.matrices import hessian_matrix
from granular_sound.operators.products import force_block
from granular_sound.operators.spectral import lanczos_largest
from granular_sound.resources import check_memory, dos_bytes

EXACT_MAX_PARTICLES = 2048  # "auto" uses dense eigvalsh up to this many active disks,
# i.e. up to 2 * 2048 degrees of freedom (with rotations: 4096 / 3 disks)


@dataclass
class DensityOfStates:
    """D(omega) on a grid.

    omega [g] (1/t0) and density [g] (t0): bin centres and histogram for "exact", grid
    points for "kpm"; density_over_omega [g] = D(omega)/omega (t0^2, the boson-peak plot).
    n_modes = 2n - 2 (3n - 2 with rotations, ``kt`` = k_t / k_n, else None);
    eigenfrequencies [n_modes] (exact only); moments [M] and
    moments_stderr [M] (kpm only, mu_0 = 1); bounds = (lambda_lo, lambda_hi) of the
    Chebyshev mapping; mass_below_zero and mass_above_grid: the shares of the
    Jackson-broadened spectrum at lambda < 0 (dropped by the conversion to omega) and above
    the grid's end (kpm); int D d omega over the grid + both = 1.
    """

    omega: np.ndarray
    density: np.ndarray
    density_over_omega: np.ndarray
    method: str
    n_active: int
    n_modes: int
    kt: float | None = None
    eigenfrequencies: np.ndarray | None = None
    moments: np.ndarray | None = None
    moments_stderr: np.ndarray | None = None
    bounds: tuple[float, float] | None = None
    vectors: int | None = None
    seed: int | None = None
    mass_below_zero: float = 0.0
    mass_above_grid: float = 0.0
    metadata: dict = field(default_factory=dict)

    def plot(self, axes=None):
        """Draw D(omega) and D(omega)/omega on two Axes (made if not given); returns them."""
        if axes is None:
            from matplotlib.figure import Figure  # no pyplot: no global backend state

            axes = Figure(figsize=(9, 3.6), layout="constrained").subplots(1, 2)
        ax1, ax2 = axes
        style = dict(lw=1.2) if self.method == "kpm" else dict(lw=1.0, drawstyle="steps-mid")
        ax1.plot(self.omega, self.density, **style)
        ax1.set_xlabel(r"$\omega\ [t_0^{-1}]$")
        ax1.set_ylabel(r"$D(\omega)$")
        keep = self.omega > 0
        ax2.plot(self.omega[keep], self.density_over_omega[keep], **style)
        ax2.set_xscale("log")
        ax2.set_xlabel(r"$\omega\ [t_0^{-1}]$")
        ax2.set_ylabel(r"$D(\omega)/\omega$")
        label = f"{self.method}, N = {self.n_active}"
        if self.kt is not None:
            label += f", k_t/k_n = {self.kt:g}"
        if self.method == "kpm":
            label += f", M = {len(self.moments)}, R = {self.vectors}"
        ax1.set_title(label, fontsize=9)
        ax2.set_title("boson-peak plot", fontsize=9)
        return axes


def check_parameters(method: str, moments: int, vectors: int, points: int) -> None:
    if method not in ("auto", "exact", "kpm"):
        raise InputError(f"method {method!r}: accepted methods are auto, exact, kpm")
    for name, v, lo in (("moments", moments, 2), ("vectors", vectors, 1), ("points", points, 2)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            shown = v.item() if isinstance(v, np.generic) else v
            raise InputError(f"{name} = {shown!r}: must be an integer >= {lo}")


def gershgorin_bound(op: ContactOperator) -> float:
    """Upper bound on the eigenvalues of D: max over rows of sum_j |D_ij| (k_n)."""
    from granular_sound.operators.matrices import stiffness_blocks

    kxx, kxy, kyy = stiffness_blocks(op)
    rows = np.repeat(np.arange(op.n), np.diff(op.offsets))

    def rowsum(w):
        return np.bincount(rows, weights=w, minlength=op.n)

    dxx, dxy, dyy = rowsum(kxx), rowsum(kxy), rowsum(kyy)
    ax = np.abs(dxx) + np.abs(dxy) + rowsum(np.abs(kxx) + np.abs(kxy))
    ay = np.abs(dyy) + np.abs(dxy) + rowsum(np.abs(kyy) + np.abs(kxy))
    return float(max(ax.max(), ay.max()))


class SpectralOperator:
    """The symmetric operator whose spectrum is taken, on blocks [n, dof, nb]:
    D (dof = 2) or, with a RotationalOperator and k_t, M^-1/2 D M^-1/2 (dof = 3)."""

    def __init__(self, op: ContactOperator, rop: RotationalOperator | None = None,
                 kt: float = 0.0):
        self.op, self.rop, self.kt = op, rop, float(kt)
        self.n = op.n
        self.dof = 2 if rop is None else 3
        self.n_modes = self.dof * self.n - 2
        if rop is not None:
            self.scale = (1.0 / np.sqrt(rop.masses)).reshape(self.n, 3, 1)
        self._scaled = None  # the block M^-1/2 x, reused from call to call

    def minus_apply(self, x: np.ndarray, zeros: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out = -A x (``zeros`` a block of x's shape, left zero)."""
        op = self.op
        if self.rop is None:
            force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, 0.0, x, zeros, out)
            return out
        if self._scaled is None or self._scaled.shape != x.shape:
            self._scaled = np.empty_like(x)
        y = np.multiply(x, self.scale, out=self._scaled)
        frictional_force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, self.rop.lever_i,
                               self.rop.lever_j, self.kt, 0.0, 0.0, y, zeros, out)
        out *= self.scale
        return out

    def remove_translations(self, r: np.ndarray) -> None:
        """Project the two translations out of r [n, dof, nb] in place (in mass-weighted
        coordinates they are (e, 0) on every disk, as the translational masses are equal)."""
        r[:, :2] -= r[:, :2].mean(axis=0, keepdims=True)

    def gershgorin(self) -> float:
        """Upper bound on the spectrum: the largest absolute row sum."""
        if self.rop is None:
            return gershgorin_bound(self.op)
        d, _ = frictional_matrices(self.rop, self.kt, 0.0, 0.0)
        return float(np.asarray(abs(mass_weighted(d, self.rop.masses)).sum(axis=1)).max())

    def dense(self) -> np.ndarray:
        """The operator as a dense [dof n, dof n] array (for eigvalsh)."""
        if self.rop is None:
            return hessian_matrix(self.op).toarray()
        d, _ = frictional_matrices(self.rop, self.kt, 0.0, 0.0)
        return mass_weighted(d, self.rop.masses).toarray()


def lanczos_bound(op: ContactOperator, steps: int = 60, margin: float = 0.01,
                  seed: int = 12345, spectrum: SpectralOperator | None = None) -> float:
    """Upper bound on the eigenvalues of D (or of ``spectrum``'s operator) from ``steps``
    Lanczos steps (k_n; 1/t0^2 with rotations).

    The largest Ritz value theta plus its residual |beta_m s_m| (an eigenvalue lies within
    it), times (1 + margin), capped by the Gershgorin bound. Without reorthogonalisation:
    only the extreme Ritz value is used, and ghosts do not move it.
    """
    spec = spectrum if spectrum is not None else SpectralOperator(op)
    shape = (spec.n, spec.dof, 1)
    zeros = np.zeros(shape)
    out = np.empty(shape)
    start = np.random.default_rng(seed).standard_normal(shape)
    est = lanczos_largest(lambda v: -spec.minus_apply(v, zeros, out), start,
                          lambda x, y: float(np.vdot(x, y)), min(steps, spec.dof * spec.n))
    bound = est.upper_bound * (1.0 + margin)
    return float(min(bound, spec.gershgorin()))


def jackson_kernel(m: int) -> np.ndarray:
    """Jackson damping factors g_k, k = 0..m-1 (Weisse et al. 2006, eq. 71)."""
    k = np.arange(m)
    q = np.pi / (m + 1)
    return ((m - k + 1) * np.cos(q * k) + np.sin(q * k) / np.tan(q)) / (m + 1)


def kpm_moments(op: ContactOperator, moments: int, vectors: int, lo: float, hi: float,
                seed: int = 0, spectrum: SpectralOperator | None = None,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Stochastic Chebyshev moments mu_k, k < moments, of D~ = (D - c)/h over the 2n - 2
    non-translational modes (of ``spectrum``'s operator over its 3n - 2 with rotations),
    with their standard errors (mu_0 = 1 exactly).

    Uses T_{2k} = 2 T_k^2 - T_0 and T_{2k+1} = 2 T_{k+1} T_k - T_1, so moments/2 block
    products suffice; three [n, dof, vectors] buffers are rotated, nothing is allocated per
    step.
    """
    spec = spectrum if spectrum is not None else SpectralOperator(op)
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    rng = np.random.default_rng(seed)
    r = rng.integers(0, 2, size=(spec.n, spec.dof, vectors)).astype(np.float64) * 2.0 - 1.0
    spec.remove_translations(r)
    zeros = np.zeros_like(r)
    buf = np.empty_like(r)

    def dot(x, y):
        return np.einsum("iab,iab->b", x, y)

    def step(t_cur, t_prev, out):
        """out = 2 D~ t_cur - t_prev (t_prev = None: out = D~ t_cur)."""
        spec.minus_apply(t_cur, zeros, out)
        np.multiply(t_cur, c, out=buf)
        out += buf  # -(D - c) t_cur
        if t_prev is None:
            out *= -1.0 / h
        else:
            out *= -2.0 / h
            out -= t_prev
        return out

    mu = np.zeros((moments, vectors))
    t_prev, t_cur, t_free = r, step(r, None, np.empty_like(r)), np.empty_like(r)
    mu0, mu1 = dot(r, r), dot(r, t_cur)
    mu[0], mu[1 % moments] = mu0, mu1
    k = 1
    while 2 * k < moments:
        mu[2 * k] = 2.0 * dot(t_cur, t_cur) - mu0
        if 2 * k + 1 < moments:
            t_next = step(t_cur, t_prev, t_free)
            mu[2 * k + 1] = 2.0 * dot(t_next, t_cur) - mu1
            t_free, t_prev, t_cur = t_prev, t_cur, t_next
        k += 1
    mu /= spec.n_modes
    mean = mu.mean(axis=1)
    err = mu.std(axis=1, ddof=1) / np.sqrt(vectors) if vectors > 1 else np.full(moments, np.nan)
    mean[0], err[0] = 1.0, 0.0
    return mean, err


def kpm_density(mu: np.ndarray, lam: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Jackson-damped eigenvalue density rho(lambda) (1/k_n) from moments mu [M]."""
    from numpy.polynomial import chebyshev

    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    x = (np.asarray(lam, dtype=np.float64) - c) / h
    coef = jackson_kernel(len(mu)) * mu
    coef[1:] *= 2.0
    inside = np.abs(x) < 1.0
    out = np.zeros_like(x)
    xi = x[inside]
    out[inside] = chebyshev.chebval(xi, coef) / (np.pi * np.sqrt(1.0 - xi**2) * h)
    return out


def kpm_mass(mu: np.ndarray, lo: float, hi: float, lam_a: float, lam_b: float) -> float:
    """Integral of the Jackson-damped KPM density over lambda in [lam_a, lam_b].

    With x = cos(theta): int T_k(x) dx / (pi sqrt(1 - x^2)) = int cos(k theta) d theta / pi.
    """
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    ta, tb = (np.arccos(np.clip((v - c) / h, -1.0, 1.0)) for v in (lam_a, lam_b))
    k = np.arange(1, len(mu))
    g = jackson_kernel(len(mu))
    terms = (np.sin(k * ta) - np.sin(k * tb)) / (k * np.pi)
    return float(mu[0] * (ta - tb) / np.pi + 2.0 * np.sum(g[1:] * mu[1:] * terms))


def dos(
    packing: Packing,
    state: PackingState | None = None,
    method: str = "auto",
    moments: int = 1000,
    vectors: int = 16,
    seed: int = 0,
    points: int = 1000,
    bins: int | None = None,
    bounds: str | tuple[float, float] = "lanczos",
    kt: float | None = None,
) -> DensityOfStates:
    """D(omega) of a packing's Hessian (rattlers excluded, translations removed).

    ``kt`` = k_t / k_n > 0: with rotations, the spectrum of M^-1/2 D M^-1/2 (3n x 3n).

    ``method``: "exact" (dense eigvalsh, histogram with ``bins`` bins, default
    ~sqrt(2n)), "kpm" (``moments`` Chebyshev moments from ``vectors`` Rademacher vectors
    drawn from ``seed``, evaluated at ``points`` frequencies from 0 to just above the top
    of the spectrum), or
    "auto" (exact up to EXACT_MAX_PARTICLES active disks). ``bounds`` for kpm: "lanczos",
    "gershgorin" or an explicit (lambda_lo, lambda_hi) enclosing the spectrum.
    """
    check_parameters(method, moments, vectors, points)
    if kt is not None:
        check_friction(kt, 0.0)
        if kt == 0:
            raise InputError("k_t / k_n = 0 with rotations: the n rotations are free (zero "
                             "modes); give k_t / k_n > 0, or no k_t for the frictionless DOS")
    st = state if state is not None else analyse(packing)
    op = build_operator(packing, st, exclude_rattlers=True, reorder=True)
    n = op.n
    if n < 3:
        raise InputError(f"only {n} non-rattler disks: need at least 3 for a density of states")
    spec = SpectralOperator(op) if kt is None else SpectralOperator(
        op, rotational_operator(op, 0.5 * packing.diameters[op.active]), kt)
    chosen = method if method != "auto" else (
        "exact" if spec.dof * n <= 2 * EXACT_MAX_PARTICLES else "kpm")
    # NOTE: dos_bytes counts 2 dof per disk; 1.5 n disks hold the 3n of rotations
    check_memory(dos_bytes(spec.dof / 2 * n, chosen == "exact", vectors, points),
                 f"the density of states of {n} disks ({chosen})")
    n_modes = spec.n_modes
    if chosen == "exact":
        lam = np.linalg.eigvalsh(spec.dense())
        scale = max(abs(lam[-1]), 1e-300)
        if np.any(np.abs(lam[:2]) > 1e-8 * scale) or lam[0] < -1e-8 * scale:
            raise InputError(f"the Hessian's lowest eigenvalues are {lam[:3]}: expected two "
                             "zero modes (translations) and no negative ones")
        freq = np.sqrt(np.clip(lam[2:], 0.0, None))
        nb = bins if bins is not None else max(10, int(np.sqrt(n_modes)))
        edges = np.linspace(0.0, freq[-1] * (1.0 + 1e-9), nb + 1)
        counts, _ = np.histogram(freq, edges)
        width = np.diff(edges)
        centre = 0.5 * (edges[1:] + edges[:-1])
        dens = counts / (n_modes * width)
        n_zero = int(np.sum(np.abs(lam) < 1e-10 * scale))
        return DensityOfStates(centre, dens, dens / centre, "exact", n, n_modes, kt,
                               eigenfrequencies=freq, metadata={"n_zero_modes": n_zero})
    if isinstance(bounds, str):
        if bounds == "lanczos":
            hi = lanczos_bound(op, spectrum=spec)
            top = hi / 1.01
        elif bounds == "gershgorin":
            top = hi = spec.gershgorin()
        else:
            raise InputError(f"bounds {bounds!r}: give lanczos, gershgorin or (lo, hi)")
        lo = -0.01 * hi
    else:
        lo, hi = (float(b) for b in bounds)
        top = hi
        if not lo < 0.0 < hi:
            raise InputError(f"bounds {bounds!r}: need lambda_lo < 0 < lambda_hi")
    mu, err = kpm_moments(op, moments, vectors, lo, hi, seed, spectrum=spec)
    # NOTE: the grid stops three Jackson widths above the top of the spectrum: closer to
    # the mapping's edge x = 1, 1/sqrt(1 - x^2) amplifies the moments' statistical noise.
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    lam_end = min(top + 3.0 * np.pi * h / moments, c + h * np.cos(np.pi / moments))
    omega = np.linspace(0.0, np.sqrt(lam_end), points)
    rho = kpm_density(mu, omega**2, lo, hi)
    return DensityOfStates(omega, 2.0 * omega * rho, 2.0 * rho, "kpm", n, n_modes, kt,
                           moments=mu, moments_stderr=err, bounds=(lo, hi), vectors=vectors,
                           seed=seed, mass_below_zero=kpm_mass(mu, lo, hi, lo, 0.0),
                           mass_above_grid=kpm_mass(mu, lo, hi, lam_end, hi))


def write_csv(path: str | os.PathLike, result: DensityOfStates, header: dict | None = None,
              *, overwrite: bool = True):
    """omega, dos, dos_over_omega columns with '#' metadata lines (atomic write; the write
    policy of :func:`granular_sound.io.atomic.check_output`, extension .csv)."""
    from granular_sound.io.atomic import atomic_path, check_output

    check_output(path, overwrite=overwrite, kind="csv")

    dof = "2n-2" if result.kt is None else "3n-2 (rotations)"
    meta = {"method": result.method, "n_active": result.n_active, "n_modes": result.n_modes,
            "normalisation": f"int D(omega) d omega = 1 over the {dof} non-translational modes",
            "units": "omega in 1/t0, D in t0, D/omega in t0^2"}
    if result.kt is not None:
        meta["kt"] = result.kt
    if result.method == "kpm":
        meta.update(moments=len(result.moments), vectors=result.vectors, seed=result.seed,
                    lambda_lo=result.bounds[0], lambda_hi=result.bounds[1],
                    kernel="Jackson", mass_below_zero=result.mass_below_zero,
                    mass_above_grid=result.mass_above_grid)
    meta.update(header or {})
    lines = [f"# granular-sound dos: {k} = {v}" for k, v in meta.items()]
    lines.append("omega,dos,dos_over_omega")
    lines += [f"{w:.10g},{d:.10g},{q:.10g}" for w, d, q in
              zip(result.omega, result.density, result.density_over_omega, strict=True)]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def write_figure(path: str | os.PathLike, result: DensityOfStates, *,
                 overwrite: bool = True) -> None:
    """Save the D(omega) and D(omega)/omega figure (format from the suffix .png, .pdf or
    .svg; atomic, the write policy of :func:`granular_sound.io.atomic.check_output`)."""
    from granular_sound.io.atomic import atomic_path, check_output

    check_output(path, overwrite=overwrite, kind="figure")

    axes = result.plot()
    fig = axes[0].figure
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".").lower() or "png"
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=150)
