"""The Newton finish (jamming/newton.py): convergence, energy descent, a true minimum, the
same packings as FIRE, its Hessian against operators.matrices, and bad input refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from granular_sound.cli.main import main
from granular_sound.errors import InputError
from granular_sound.jamming import newton
from granular_sound.jamming.mixture import bidisperse_diameters, box_for
from granular_sound.jamming.newton import NewtonParams, energy_change, hessian, newton_minimize
from granular_sound.jamming.packing import analyse, make_packing

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def pairs512():
    """(FIRE, Newton) packings of 512 disks at phi = 0.9 from the same seeds."""
    return [(make_packing(512, seed=s), make_packing(512, seed=s, minimizer="newton"))
            for s in SEEDS]


def _start(n, seed, phi=0.9):
    diam = bidisperse_diameters(n, 1.4, 0.5)
    box = box_for(diam, phi, 1.0)
    return np.random.default_rng(seed).random((n, 2)) * box.lengths, diam, box


def test_reaches_tolerance_quickly(pairs512):
    for _, pk in pairs512:
        st = analyse(pk)
        assert st.max_force < 1e-9 and st.jammed(1e-9)
        m = pk.metadata
        assert m["minimizer_name"] == "newton" and 1 <= m["newton_steps"] <= 20
        assert 1 <= m["factorizations"] <= m["newton_steps"] + m["failed_factorizations"]
        assert json.loads(m["newton_params"])["handover"] == NewtonParams().handover


def test_far_below_tolerance():
    """Quadratic convergence: a tolerance FIRE needs thousands more iterations for."""
    pos, diam, box = _start(384, 5)
    r = newton_minimize(pos, diam, box, 1e-13)
    assert r.converged and r.max_force < 1e-13 and r.newton_steps <= 12


def test_energy_decreases_every_kept_step():
    """Every kept step lowers the energy, and the finish ends below FIRE's hand-over state."""
    from granular_sound.jamming.fire import fire_minimize
    from granular_sound.jamming.forces import harmonic_forces

    pos, diam, box = _start(1024, 7)
    steps = []
    r = newton_minimize(pos, diam, box, 1e-11, NewtonParams(handover=1e-4),
                        observer=steps.append)
    assert r.converged and r.newton_steps >= 2
    kept = [s.energy_change for s in steps if s.kept]
    assert kept and all(de < 0 for de in kept)
    assert all(s.ratio > NewtonParams().accept_ratio for s in steps if s.kept)
    handover = fire_minimize(pos, diam, box, 1e-4).positions
    assert harmonic_forces(r.positions, diam, box)[1] < harmonic_forces(handover, diam, box)[1]


def test_true_minimum(pairs512):
    """D of the non-rattlers is positive semidefinite with exactly the two translations as
    zero modes (rigid, stable), and its zero modes are the translations."""
    for _, pk in pairs512[:2]:
        st = analyse(pk)
        d = hessian(pk.n, st.contacts, ~st.rattlers).toarray()
        w, v = np.linalg.eigh(d)
        assert w[0] > -1e-10
        assert np.sum(np.abs(w) < 1e-9) == 2 and w[2] > 1e-6
        tx = np.zeros(len(d))
        tx[0::2] = 1.0
        tx /= np.linalg.norm(tx)
        assert np.linalg.norm(v[:, :2].T @ tx) == pytest.approx(1.0, abs=1e-8)


def test_same_packings_as_fire(pairs512):
    """Z, pressure, energy and rattlers as FIRE-only packings from the same seeds (the two
    usually reach the same minimum; the tolerances allow a nearby one)."""
    a = np.array([[analyse(p).z, analyse(p).pressure, analyse(p).energy, analyse(p).n_rattlers]
                  for p, _ in pairs512])
    b = np.array([[analyse(p).z, analyse(p).pressure, analyse(p).energy, analyse(p).n_rattlers]
                  for _, p in pairs512])
    assert np.abs(b[:, 0] - a[:, 0]).max() < 0.02
    assert np.abs(b[:, 1] / a[:, 1] - 1).max() < 0.01
    assert np.abs(b[:, 2] / a[:, 2] - 1).max() < 0.02
    assert np.abs(b[:, 3] - a[:, 3]).max() <= 2


def test_hessian_matches_operators(packing256):
    from granular_sound.operators.matrices import build_matrices

    pk, st = packing256
    m = build_matrices(pk, st)
    d = hessian(pk.n, st.contacts, ~st.rattlers, shift=1e-3)
    assert np.array_equal(m.active, np.flatnonzero(~st.rattlers))
    assert abs(d - m.D).max() == pytest.approx(1e-3, rel=1e-12)
    assert abs(d - d.T).max() == 0.0


def test_energy_change_exact():
    """Against E(after) - E(before) for a large step, and against -F.u for a tiny one (where
    the difference of totals is lost to rounding)."""
    from granular_sound.jamming.forces import harmonic_forces

    pos, diam, box = _start(300, 2)
    pos = newton_minimize(pos, diam, box, 1e-4, NewtonParams(handover=1e-4)).positions
    i, j, s, _, _ = newton._pairs(pos, diam, box, 0.2)
    dr, r = newton._geometry(pos, box, i, j)
    rng = np.random.default_rng(0)
    u = 0.02 * rng.standard_normal(pos.shape)
    f0, e0 = harmonic_forces(pos, diam, box)
    _, e1 = harmonic_forces(pos + u, diam, box)
    assert energy_change(dr, r, s, u[i] - u[j]) == pytest.approx(e1 - e0, rel=1e-9)
    u = 1e-12 * rng.standard_normal(pos.shape)
    assert energy_change(dr, r, s, u[i] - u[j]) == pytest.approx(-np.sum(f0 * u), rel=1e-6)


def test_below_jamming_finishes_by_fire():
    pk = make_packing(200, seed=1, phi=0.6, minimizer="newton")
    assert analyse(pk).max_force < 1e-9


@pytest.mark.parametrize("kwargs", [
    {"minimizer": "lbfgs"},
    {"minimizer": "newton", "backend": "jax"},
    {"minimizer": "newton", "newton_params": NewtonParams(handover=-1.0)},
    {"minimizer": "newton", "newton_params": NewtonParams(trust_radius=1.0)},
    {"minimizer": "newton", "newton_params": NewtonParams(max_steps=0)},
    {"minimizer": "newton", "newton_params": NewtonParams(accept_ratio=float("nan"))},
])
def test_bad_input_refused(kwargs):
    with pytest.raises(InputError):
        make_packing(64, **kwargs)


def test_factor_too_large_refused():
    with pytest.raises(InputError, match="Cholesky factor"):
        newton.check_memory(newton.factor_bytes(10**12), "the Cholesky factor of the Hessian")


def test_cli(tmp_path, capsys):
    out = tmp_path / "p.h5"
    assert main(["pack", "--n", "256", "--seed", "3", "--out", str(out), "--minimizer",
                 "newton"]) == 0
    _, err = capsys.readouterr()
    assert "Newton step" in err
    from granular_sound.io.formats import load_configuration

    meta = load_configuration(out).metadata
    assert meta["factorizations"] >= 1 and meta["max_force"] < 1e-9
    assert meta["minimizer_name"] == "newton" and meta["newton_steps"] >= 1
    bad = tmp_path / "q.h5"
    assert main(["pack", "--n", "256", "--out", str(bad), "--minimizer", "cg"]) == 2
    assert "--minimizer" in capsys.readouterr().err and not bad.exists()
