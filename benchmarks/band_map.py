"""The integrator map on a line made of many modes: where the remaining error of a fit is.

    python benchmarks/band_map.py [--spp 60 40 30 20 15] [--width 0.005 0.01 0.02]

The analysis maps a run back to Eq. (1) by the exact map of one mode
(``analysis.integrator_map``). A wave in a disordered packing is a line of many modes
spread around Omega, each carried exactly by the scheme, so mapping one fitted pole leaves
the error of a spread line, and mapping the records pole by pole what the pencil's poles do
not resolve. This script
measures it on a model line, without a packing: M modes at frequencies Omega = 1 + w tan(.)
/ 2 (a Lorentzian of half-width w/2, cut at |Omega - 1| < 0.5), equal weights, either
undamped (a line broadened by scattering, eps = 0) or each with beta = 0.03 (damped). The
exact VAF is the mean of the modes' cos(Omega t) (or their damped forms); a run's is the
mean of ``dynamics.schemes.scheme_vaf`` of each mode (the scheme's exact discrete VAF), on
the records t = p h, over 8 periods of a T wave (21 L periods, v_L / v_T = 2.6), at
``spp`` steps per period of Omega. Both are fitted by ``analysis.fitting.fit_vaf`` (Eq. 7
and the damped harmonic oscillator), the run's fit mapped as the analysis maps it
(``integrator_map.map_fit``: Eq. 7's pole by the closed form, the oscillator refitted with
the scheme's own VAF of one mode, exact for one mode); the columns
are |Omega / Omega_exact - 1| and |Gamma / Gamma_exact - 1| of the mapped fit against the
fit of the exact VAF, for

- ``pencil``: the analysis as it is for Crank-Nicolson runs (``integrator_map.unmap_vaf``:
  the records written as a sum of exponentials by the matrix pencil method, every pole
  mapped back, then fitted);
- ``pole``: one fit mapped (the analysis of Verlet runs, and of Crank-Nicolson records the
  pencil cannot decompose);
- ``lines``: every mode's discrete line moved to its continuous frequency by the undamped
  map of the scheme, its width scaled by the map's derivative (what
  ``integrator_map.map_spectrum`` does to a spectrum's frequency axis), then fitted: the
  error left if the analysis mapped frequencies rather than one pole;
- ``sdirk4``: Crouzeix's 3-stage SDIRK (order 4, A-stable, three solves per step with one
  real factorisation; not a scheme of the package), its fitted pole mapped by its own
  stability function: what a higher-order implicit scheme would leave.
"""

from __future__ import annotations

import argparse

import numpy as np

from granular_sound.analysis.fitting import fit_vaf
from granular_sound.analysis.integrator_map import map_fit, unmap_vaf
from granular_sound.dynamics.schemes import discrete_rates, scheme_vaf

V_RATIO = 2.6  # v_L / v_T: a block runs 8 T periods, 21 periods of its L wave

# Crouzeix's SDIRK: gamma = 1/2 + cos(pi/18)/sqrt(3)
G = 0.5 + np.cos(np.pi / 18) / np.sqrt(3)
A_SDIRK = np.array([[G, 0, 0], [0.5 - G, G, 0], [2 * G, 1 - 4 * G, G]])
B_SDIRK = np.array([1, 6 * (2 * G - 1) ** 2 - 2, 1]) / (6 * (2 * G - 1) ** 2)


def sdirk_r(z: complex) -> complex:
    """Its stability function R(z) = 1 + z b.(I - z A)^-1 1."""
    return 1 + z * B_SDIRK @ np.linalg.solve(np.eye(3) - z * A_SDIRK, np.ones(3))


def sdirk_inverse(s_d: complex, h: float) -> complex:
    """The continuous pole s with R(h s) = exp(h s_d), by Newton from s_d."""
    w, s = np.exp(h * s_d), s_d
    for _ in range(60):
        d = (sdirk_r(h * (s + 1e-7)) - sdirk_r(h * (s - 1e-7))) / 2e-7
        step = (sdirk_r(h * s) - w) / d
        s -= step
        if abs(step) < 1e-15 * abs(s):
            break
    return s


def modes(width: float, beta: float, m: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(lambda, beta) of the line's modes: frequencies 1 + width tan(pi (u - 1/2)) / 2."""
    u = np.random.default_rng(seed).random(m)
    om = 1.0 + 0.5 * width * np.tan(np.pi * (u - 0.5)).clip(-20, 20)
    om = om[np.abs(om - 1.0) < 0.5]
    return om**2 + 0.25 * beta**2, np.full(om.size, beta)


def exact_vaf(t, lam, beta, poles=None):
    """Mean VAF of modes started at x = 0, v = 1: v(t) = Re[(s e^{s' t} - s* e^{s'* t}) /
    (s - s*)] with s the poles of Eq. (1) (the amplitudes: a linear scheme keeps the
    eigenvectors) and s' = ``poles`` (default s)."""
    s = -0.5 * beta + 1j * np.sqrt(lam - 0.25 * beta**2)
    e = np.exp(np.outer(t, s if poles is None else poles))
    return np.real((s * e - np.conj(s) * np.conj(e)) / (s - np.conj(s))).mean(axis=1)


def rel(fit, ref) -> tuple[float, float]:
    return abs(fit.omega / ref.omega - 1), abs(fit.gamma / ref.gamma - 1)


def row(width, beta, spp, model, m, seed) -> list[float]:
    lam, bet = modes(width, beta, m, seed)
    h = 2 * np.pi / spp
    p = np.arange(int(8 * V_RATIO * spp))
    t = p * h
    ref = fit_vaf(t, exact_vaf(t, lam, bet), model=model)
    run = np.mean([scheme_vaf(h, a, b, p, "crank-nicolson")
                   for a, b in zip(lam, bet, strict=True)], axis=0)
    out = list(rel(fit_vaf(t, unmap_vaf(t, run, h), model=model), ref))
    f = fit_vaf(t, run, model=model)
    out += list(rel(map_fit(f, t, run, h, "crank-nicolson"), ref))
    # every line to its continuous frequency by the undamped map, width by its derivative
    s_lines = []
    for a, b in zip(lam, bet, strict=True):
        om_d, ga_d = discrete_rates(h, a, b, "crank-nicolson")
        s_lines.append(-ga_d / np.cos(0.5 * om_d * h) ** 2
                       + 1j * (2 / h) * np.tan(0.5 * om_d * h))
    lines = fit_vaf(t, exact_vaf(t, lam, bet, np.array(s_lines)), model=model)
    out += list(rel(lines, ref))
    # SDIRK4: each mode's poles through R, the fitted pole back through R^-1
    s = -0.5 * bet + 1j * np.sqrt(lam - 0.25 * bet**2)
    s_d = np.log([sdirk_r(h * x) for x in s]) / h
    f4 = fit_vaf(t, exact_vaf(t, lam, bet, s_d), model=model)
    s4 = sdirk_inverse(complex(-f4.gamma, f4.omega), h)
    out += [abs(s4.imag / ref.omega - 1), abs(-s4.real / ref.gamma - 1)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=float, nargs="+", default=[60, 40, 30, 20, 15],
                    help="steps per period of the line")
    ap.add_argument("--width", type=float, nargs="+", default=[0.005, 0.02],
                    help="the Lorentzian's full width (Omega = 1)")
    ap.add_argument("--beta", type=float, nargs="+", default=[0.0, 0.03])
    ap.add_argument("--model", default="paper", choices=["paper", "dho"])
    ap.add_argument("--modes", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if min(a.spp) < 4:
        ap.error(f"--spp {min(a.spp):g}: steps per period must be >= 4")
    if min(a.width) < 0 or min(a.beta) < 0:
        ap.error("--width and --beta must be >= 0")
    if a.modes < 1:
        ap.error(f"--modes {a.modes}: must be >= 1")
    print(f"model line: {a.modes} modes, fit model {a.model}; relative errors of the mapped "
          "fit against the fit of the exact VAF (Omega / Gamma)")
    print("| width | beta | steps per period | pencil (the analysis) | pole | lines | sdirk4 |")
    print("|---|---|---|---|---|---|---|")
    for width in a.width:
        for beta in a.beta:
            for spp in a.spp:
                e = row(width, beta, spp, a.model, a.modes, a.seed)
                cells = " | ".join(f"{e[i]:.1e} / {e[i + 1]:.1e}" for i in range(0, 8, 2))
                print(f"| {width:g} | {beta:g} | {spp:g} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
