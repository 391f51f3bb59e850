import numpy as np
import pytest

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.jamming.contacts import Contacts, coordination, find_contacts, find_rattlers
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.fire import fire_minimize
from granular_sound.jamming.forces import harmonic_energy_naive, harmonic_forces
from granular_sound.jamming.packing import MinimizationFailed, analyse, make_packing


def naive_forces(pos, diam, box):
    """O(N^2) forces in plain numpy, independent of the cell list and the minimiser."""
    dr = box.minimum_image(pos[:, None, :] - pos[None, :, :])
    r = np.sqrt((dr**2).sum(-1))
    np.fill_diagonal(r, 1e300)
    xi = 0.5 * (diam[:, None] + diam[None, :]) - r
    f = np.where(xi > 0, xi / r, 0.0)[..., None] * dr
    return f.sum(1)


def test_area_fraction_includes_pi(packing256):
    p, _ = packing256
    assert abs(np.pi * np.sum(p.diameters**2) / (4 * p.box.lx * p.box.ly) - 0.9) < 1e-12
    assert abs(p.phi - 0.9) < 1e-12


def test_paper_box_sizes_follow_erratum():
    # docs/PHYSICS.md: N = 2048 gives L = 42.86, so 2 * 2 pi / L = 0.293 (the paper's k ~ 0.29)
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    box = box_for(bidisperse_diameters(2048, 1.4, 0.5), 0.9)
    assert box.lx == pytest.approx(42.86, abs=0.01)
    assert 2 * 2 * np.pi / box.lx == pytest.approx(0.293, abs=5e-4)
    big = box_for(bidisperse_diameters(2_097_152, 1.4, 0.5), 0.9)
    assert big.lx == pytest.approx(1371.5, abs=0.1)


def test_rectangular_box_and_fraction():
    p = make_packing(300, seed=5, aspect_ratio=2.0, fraction_large=0.3)
    assert p.box.ly == pytest.approx(2 * p.box.lx, rel=1e-14)
    assert abs(p.phi - 0.9) < 1e-12
    assert np.sum(p.diameters > 1) == 90
    f = naive_forces(p.positions, p.diameters, p.box)
    assert np.sqrt((f**2).sum(1)).max() < 1e-9


def test_max_acceleration_below_tolerance_recomputed(packing1024):
    p, st = packing1024
    f = naive_forces(p.positions, p.diameters, p.box)
    fmax = np.sqrt((f**2).sum(1)).max()
    assert fmax < 1e-9
    assert st.max_force == pytest.approx(fmax, rel=1e-6, abs=1e-14)


def test_z_and_pressure_at_phi_09(packing1024):
    # Ranges from our own runs: N = 1024, phi = 0.9, seeds 0..11 with FIRE 2.0 as shipped
    # gave Z = 4.884 +- 0.010 (4.866 .. 4.906) and p = 0.0300 +- 0.0006 (0.0287 .. 0.0312);
    # the bounds are the mean +- ~5 standard deviations.
    _, st = packing1024
    assert 4.83 < st.z < 4.94
    assert 0.0270 < st.pressure < 0.0330
    assert st.n_rattlers < 10
    assert st.jammed(1e-9)


def test_same_seed_bit_identical():
    a = make_packing(200, seed=3)
    b = make_packing(200, seed=3)
    c = make_packing(200, seed=4)
    assert np.array_equal(a.positions, b.positions) and a.identity == b.identity
    assert not np.array_equal(a.positions, c.positions)


def test_forces_are_minus_energy_gradient():
    rng = np.random.default_rng(1)
    box = Box(9.0, 7.0)
    pos = rng.random((40, 2)) * box.lengths
    diam = np.where(rng.random(40) < 0.5, 1 / 1.2, 1.4 / 1.2)
    f, e = harmonic_forces(pos, diam, box)
    assert e == pytest.approx(harmonic_energy_naive(pos, diam, box), rel=1e-12)
    h = 1e-6
    for i in (0, 7, 21):
        for a in (0, 1):
            pp, pm = pos.copy(), pos.copy()
            pp[i, a] += h
            pm[i, a] -= h
            fd = -(harmonic_energy_naive(pp, diam, box) - harmonic_energy_naive(pm, diam, box))
            assert f[i, a] == pytest.approx(fd / (2 * h), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("lx, ly", [(15.0, 11.0), (4.5, 4.5), (6.0, 30.0), (44.0, 41.0)])
@pytest.mark.parametrize("parallel", [False, True])
def test_cell_list_equals_brute_force(lx, ly, parallel):
    """Boxes of 3, 4 and many cells a side; positions given outside the box (the list must
    not depend on the periodic image they are given in); serial and parallel scans."""
    from granular_sound.jamming.neighbors import build_neighbor_list

    rng = np.random.default_rng(2)
    box = Box(lx, ly)
    n = max(8, int(0.9 * lx * ly))
    inside = rng.random((n, 2)) * box.lengths
    pos = inside + box.lengths * rng.integers(-2, 3, size=(n, 2))
    pos[0] = [-1e-17, box.ly * (1 - 1e-16)]
    diam = np.where(rng.random(n) < 0.5, 1 / 1.2, 1.4 / 1.2)
    off, nbr, wrap = build_neighbor_list(pos, diam, box, 0.3, return_wrap=True,
                                         parallel=parallel)
    got = {(i, int(j)) for i in range(n) for j in nbr[off[i]:off[i + 1]]}
    dr = box.minimum_image(pos[:, None] - pos[None])
    r = np.sqrt((dr**2).sum(-1))
    cut = 0.5 * (diam[:, None] + diam[None]) + 0.3
    want = {(i, j) for i, j in zip(*np.nonzero(r < cut), strict=True) if i != j}
    assert got == want and len(want) > n
    # wrap[i] = 0 promises that, for positions wrapped into the box, x_i - x_j is the
    # nearest image for every neighbour j of i
    w = box.wrap(pos)
    for i in np.nonzero(wrap == 0)[0]:
        js = nbr[off[i]:off[i + 1]]
        raw = w[i] - w[js]
        np.testing.assert_array_equal(raw, box.minimum_image(raw))
    assert (wrap == 0).any() == (min(lx, ly) > 4 * (1.4 / 1.2 + 0.3))


def test_fire_two_overlapping_disks_separate():
    box = Box(10.0, 10.0)
    pos = np.array([[5.0, 5.0], [5.6, 5.2]])
    diam = np.array([1.0, 1.0])
    res = fire_minimize(pos, diam, box, tolerance=1e-12)
    assert res.converged and res.energy < 1e-20
    r = np.linalg.norm(res.positions[0] - res.positions[1])
    assert 1.0 - 1e-10 < r < 1.1  # no overlap left; FIRE may coast a little
    # momentum is conserved by pair forces: the centre of mass does not move
    assert np.allclose(res.positions.mean(0), pos.mean(0), atol=1e-12)


def test_fire_recovers_the_crystal_minimum():
    c = triangular_crystal(8, 8, spacing=0.95)
    rng = np.random.default_rng(0)
    pos = c.positions + 0.01 * rng.standard_normal(c.positions.shape)
    res = fire_minimize(pos, c.diameters, c.box, tolerance=1e-11)
    assert res.converged
    exact = 3 * c.n * 0.5 * 0.05**2  # three bonds per disk, overlap d - a = 0.05
    assert res.energy == pytest.approx(exact, rel=1e-10)
    shift = c.box.minimum_image(res.positions - c.positions)
    assert np.ptp(shift, axis=0).max() < 1e-9  # a rigid translation of the lattice


def test_budget_exhausted_raises():
    with pytest.raises(MinimizationFailed, match="max_iterations"):
        make_packing(256, seed=1, max_iterations=50)


@pytest.mark.parametrize(
    "kwargs",
    [dict(n=1), dict(n=2.5), dict(n=100, phi=1.0), dict(n=100, phi=0.0),
     dict(n=100, size_ratio=0.9), dict(n=100, fraction_large=1.5),
     dict(n=100, tolerance=0.0), dict(n=100, aspect_ratio=-1.0)],
)
def test_bad_parameters_rejected(kwargs):
    with pytest.raises(InputError):
        make_packing(**kwargs)


def test_rattlers_removed_iteratively():
    # 0-1-2-3 form a rigid K4-like cluster (each has 3 contacts); 4 touches 0, 1, 5;
    # 5 touches only 4 -> 5 is a rattler, then 4 has 2 live contacts -> rattler too.
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (0, 4), (1, 4), (4, 5)]
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    m = len(pairs)
    c = Contacts(i, j, np.tile([1.0, 0.0], (m, 1)), np.ones(m), np.full(m, 0.01))
    r = find_rattlers(6, c)
    assert r.tolist() == [False, False, False, False, True, True]
    assert coordination(c, r) == pytest.approx(3.0)


def test_unjammed_packing_is_not_jammed():
    p = make_packing(200, seed=0, phi=0.7)
    st = analyse(p)
    assert st.z == 0.0 and not st.jammed(1e-9)
    assert st.n_rattlers == 200  # every disk is loose
    c = find_contacts(p.positions, p.diameters, p.box)
    assert len(c) == 0 or c.overlap.max() < 1e-8  # only residual overlaps at the tolerance


def test_skin_shrinks_to_fit_a_small_box():
    """The default Verlet skin (0.45) would not fit the box of 10 disks at phi = 0.9
    (side 2.99 < 2 (d_max + skin) = 3.23); the skin shrinks to half the room the minimum
    image leaves, the packing is made and is in force balance. A box too small for any
    skin (a side below 2 d_max) is refused."""
    from granular_sound.jamming.fire import FireParams
    from granular_sound.jamming.neighbors import fitted_skin

    diam = np.array([1.0, 1.4]) / 1.2
    assert fitted_skin(0.45, Box(10.0, 10.0), diam) == 0.45
    limit = 0.5 * 2.99 - 1.4 / 1.2
    assert fitted_skin(0.45, Box(2.99, 4.0), diam) == pytest.approx(0.5 * limit, rel=1e-15)
    with pytest.raises(InputError, match="too small"):
        fitted_skin(0.45, Box(2.3, 4.0), diam)
    side = np.sqrt(np.pi / 4 * 10 * (1.0 + 1.4**2) / 2 / 1.2**2 / 0.9)  # N = 10, phi = 0.9
    assert side < 2 * (1.4 / 1.2 + FireParams().skin)  # the default skin does not fit
    with pytest.raises(InputError, match="skin -0.1"):
        fitted_skin(-0.1, Box(10.0, 10.0), diam)
    p = make_packing(10, seed=0, tolerance=1e-9)
    assert p.box.lx == pytest.approx(side, rel=1e-12)
    forces, _ = harmonic_forces(p.positions, p.diameters, p.box)
    assert 0 < np.abs(forces).max() < 1e-9


@pytest.mark.parametrize("gap, refused", [(0.4e-6, True), (0.99e-6, True), (1.5e-6, False),
                                          (0.5, False)])
@pytest.mark.parametrize("across", [False, True])
def test_check_separation_refuses_coincident_disks_across_the_boundary(gap, refused, across):
    """The one-pass check and the pair path decide alike: a pair closer than
    COINCIDENT_DISTANCE d0 (also through the periodic boundary) is refused by name, one
    farther apart passes."""
    from granular_sound.jamming.contacts import COINCIDENT_DISTANCE, check_separation

    rng = np.random.default_rng(5)
    box = Box(20.0, 16.0)
    pos = np.array([[x, y] for x in np.arange(1.0, 20.0, 2.5) for y in np.arange(1.0, 16.0,
                                                                                  2.5)])
    pos += rng.uniform(-0.2, 0.2, pos.shape)
    diam = np.ones(len(pos))
    k = 7
    x0 = 20.0 - 0.5 * gap if across else pos[k, 0]
    pos[k] = [x0, 8.3]
    pos[k + 1] = [(x0 + gap) % 20.0, 8.3]
    assert COINCIDENT_DISTANCE == 1e-6
    if refused:
        with pytest.raises(InputError, match=f"disks {k} and {k + 1} are at distance"):
            check_separation(pos, diam, box)
    else:
        check_separation(pos, diam, box)
