"""FIRE with a control per domain (``FireParams.domain_disks``, ``minimizer="domain-fire"``):
one domain is FIRE itself to the last bit, each domain's restart touches its own disks
only, many domains reach the paper's criterion, and the minimiser names and their checks.
The packings' statistics against FIRE's over 8 seeds are in tests/test_newton_validation.py
(``-m validate``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_packing import naive_forces

from granular_sound.errors import InputError
from granular_sound.jamming import fire
from granular_sound.jamming.minimizers import (
    DOMAIN_DISKS,
    DOMAIN_FIRE_MIN_N,
    check_minimizer,
    resolve_minimizer,
)
from granular_sound.jamming.mixture import bidisperse_diameters, box_for
from granular_sound.jamming.packing import analyse, make_packing
from granular_sound.study.config import preset


def _start(n, seed=0):
    d = bidisperse_diameters(n, 1.4, 0.5)
    box = box_for(d, 0.9)
    from granular_sound.geometry.ordering import morton_order

    pos = np.random.default_rng(seed).random((n, 2)) * box.lengths
    order = morton_order(pos, box)
    return pos[order], d[order], box


def test_one_domain_is_fire_bitwise():
    """Below 2048 disks the reduction has one chunk, so one domain sums the same numbers in
    the same order as the global control: the same trajectory to the last bit."""
    pos, d, box = _start(1024, seed=5)
    a = fire.fire_minimize(pos, d, box)
    b = fire.fire_minimize(pos, d, box, params=fire.FireParams(domain_disks=1024))
    assert a.converged and b.converged
    assert a.iterations == b.iterations
    np.testing.assert_array_equal(a.positions, b.positions)


def test_restart_of_one_domain_leaves_the_other_alone():
    """Two domains, one going uphill (v = -F: P < 0), one downhill (v = +F): after one
    iteration the first has restarted (its dt times f_dec, alpha back to alpha_start, its
    velocities zeroed before the kick, so along F), the second has not (dt and alpha as
    they were, its velocities mixed from v = F)."""
    pos, d, box = _start(4096, seed=2)
    p = fire.FireParams(domain_disks=2048)
    eng = fire._Engine(pos, d, box, p)
    eng.auto, eng.mode = False, 0
    assert eng.domains == 2 and eng.part.shape == (2, 6)
    half = 2048
    eng.vel[:half] = -eng.force[:half]
    eng.vel[half:] = eng.force[half:]
    eng.evaluate()
    assert eng.dst[0, fire._POWER] < 0 < eng.dst[1, fire._POWER]
    eng.dist[:, fire._IT] = 100  # past n_delay: a restart shrinks dt
    eng.ist[fire._IT] = 100
    eng.dst[:, fire._DT] = 0.2
    eng.dst[:, fire._ALPHA] = 0.05
    f0 = eng.force.copy()
    eng.advance(1, -1.0)
    assert eng.dst[0, fire._DT] == pytest.approx(0.2 * p.f_dec, rel=1e-15)
    assert eng.dst[0, fire._ALPHA] == p.alpha_start
    assert eng.dst[1, fire._DT] == 0.2 and eng.dst[1, fire._ALPHA] == 0.05
    assert eng.dist[0, fire._NNEG] == 1 and eng.dist[1, fire._NPOS] == 1
    # domain 0: v = (1 - alpha) dt F + scale F, parallel to the old forces
    v0, g0 = eng.vel[:half], f0[:half]
    cross = v0[:, 0] * g0[:, 1] - v0[:, 1] * g0[:, 0]
    assert np.max(np.abs(cross)) < 1e-12 * np.max(np.abs(v0)) * np.max(np.abs(g0))
    assert np.sum(v0 * g0) > 0
    # domain 1: mixed from v = F, so (1 - alpha)(1 + dt) F + scale F, also along F, larger
    v1 = eng.vel[half:]
    ratio = np.linalg.norm(v1) / np.linalg.norm(f0[half:])
    assert ratio > 0.95 * (1 + 0.2)


def test_serial_and_parallel_domains_agree_bitwise():
    pos, d, box = _start(4096, seed=9)
    runs = []
    for mode in (0, 1):
        eng = fire._Engine(pos, d, box, fire.FireParams(domain_disks=512))
        eng.auto, eng.mode = False, mode
        eng.advance(150, -1.0)
        runs.append((eng.pos.copy(), eng.dst.copy(), eng.builds))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2] > 1


def test_many_domains_reach_the_criterion_and_record_it():
    p = make_packing(4096, seed=1, minimizer="domain-fire",
                     fire_params=fire.FireParams(domain_disks=256))
    f = naive_forces(p.positions, p.diameters, p.box)
    assert np.sqrt((f**2).sum(1)).max() < 1e-9
    st = analyse(p)
    assert 4.83 < st.z < 4.94 and 0.027 < st.pressure < 0.033
    m = p.metadata
    assert m["minimizer_name"] == "domain-fire" and m["fire_domains"] == 16
    assert json.loads(m["fire_params"])["domain_disks"] == 256
    assert "16 domains" in m["minimizer"]


def test_default_domain_size_and_auto_rule():
    assert resolve_minimizer("auto", DOMAIN_FIRE_MIN_N - 1) == "fire"
    assert resolve_minimizer("auto", DOMAIN_FIRE_MIN_N) == "domain-fire"
    assert resolve_minimizer("auto", DOMAIN_FIRE_MIN_N, backend="jax") == "fire"
    assert resolve_minimizer("newton", 10**7) == "newton"
    assert fire.n_domains(2**21, DOMAIN_DISKS) == 256
    assert fire.n_domains(100, DOMAIN_DISKS) == 1 and fire.n_domains(100, 0) == 0
    p = make_packing(600, seed=0)  # auto below the threshold: FIRE with one control
    assert p.metadata["minimizer_name"] == "fire"
    q = make_packing(600, seed=0, minimizer="fire")
    np.testing.assert_array_equal(p.positions, q.positions)


@pytest.mark.parametrize("value", [-1, 1.5, True, "8"])
def test_bad_domain_size_rejected(value):
    with pytest.raises(InputError, match="domain_disks"):
        fire.FireParams(domain_disks=value)


def test_bad_minimizer_combinations_rejected():
    with pytest.raises(InputError, match="accepted are auto, fire, domain-fire, newton"):
        check_minimizer("lbfgs")
    with pytest.raises(InputError, match="numba backend only"):
        make_packing(256, minimizer="domain-fire", backend="jax")
    with pytest.raises(InputError, match="only with"):
        make_packing(256, minimizer="fire", fire_params=fire.FireParams(domain_disks=64))


def test_study_config_takes_the_names():
    cfg = preset("tiny")
    assert cfg.minimizer == "auto"
    bad = cfg.to_dict()
    bad["minimizer"] = "lbfgs"
    from granular_sound.study.config import StudyConfig

    with pytest.raises(InputError, match="minimizer"):
        StudyConfig.from_dict(bad).validate(memory=False)


def test_relax_uses_domains_in_morton_order_and_keeps_the_file_order(monkeypatch):
    """Where ``auto`` takes domains (the threshold lowered here), a configuration in random
    order is relaxed with its domains cut in Morton order and comes back in its own order,
    each row the same disk a little moved, to the criterion."""
    from granular_sound.jamming import minimizers
    from granular_sound.jamming import packing as packing_module
    from granular_sound.jamming.packing import Packing, relax

    p = make_packing(1024, seed=4)
    rng = np.random.default_rng(0)
    perm = rng.permutation(p.n)
    moved = p.box.wrap(p.positions[perm] + 0.02 * rng.standard_normal((p.n, 2)))
    shuffled = Packing(moved, p.diameters[perm], p.box)
    monkeypatch.setattr(minimizers, "DOMAIN_FIRE_MIN_N", 512)
    monkeypatch.setattr(packing_module, "DOMAIN_DISKS", 128)
    seen = {}
    real = packing_module.fire_minimize

    def spy(pos, diam, box, tol, maxit, params, backend):
        seen["domains"] = params.domain_disks
        seen["first"] = pos[0].copy()
        return real(pos, diam, box, tol, maxit, params, backend=backend)

    monkeypatch.setattr(packing_module, "fire_minimize", spy)
    r = relax(shuffled)
    assert seen["domains"] == 128
    assert not np.array_equal(seen["first"], moved[0])  # FIRE saw the Morton order
    np.testing.assert_array_equal(r.diameters, shuffled.diameters)
    d = p.box.minimum_image(r.positions - moved)
    assert np.max(np.hypot(d[:, 0], d[:, 1])) < 0.5
    f = naive_forces(r.positions, r.diameters, r.box)
    assert np.sqrt((f**2).sum(1)).max() < 1e-9


def test_a_stalled_run_stops_with_the_reason(monkeypatch, tmp_path, capsys):
    """A run whose best max |F| does not halve within ``stall_iterations`` stops unconverged,
    says so in one line, and ``pack`` writes nothing; a bad budget is refused first."""
    from granular_sound.cli.main import main
    from granular_sound.jamming import fire_driver
    from granular_sound.jamming.packing import MinimizationFailed

    monkeypatch.setattr(fire_driver, "STALL_CHECK_EVERY", 10)
    pos, d, box = _start(1024, seed=3)
    r = fire.fire_minimize(pos, d, box, params=fire.FireParams(stall_iterations=10))
    assert r.stalled and not r.converged and r.iterations < 3000
    free = fire.fire_minimize(pos, d, box)
    assert free.converged and not free.stalled
    with pytest.raises(MinimizationFailed, match="stalled: its best max \\|F\\| did not halve "
                                                 "within 10 iterations"):
        make_packing(1024, seed=3, fire_params=fire.FireParams(stall_iterations=10))
    out = tmp_path / "p.h5"
    assert main(["pack", "--n", "1024", "--seed", "3", "--out", str(out),
                 "--stall-iterations", "10", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "raise --stall-iterations" in err and "nothing written" in err and not out.exists()
    assert main(["pack", "--n", "64", "--out", str(out), "--stall-iterations", "-1"]) == 2
    assert "--stall-iterations -1" in capsys.readouterr().err and not out.exists()
