"""The Newton finish (jamming/newton.py) and FIRE with domains (``minimizer="domain-fire"``)
do not change the physics of the packings.

Each seed is made two ways from the same random start: FIRE alone to max |F_i|/m < 1e-9
(the paper's protocol), and either FIRE to the hand-over tolerance, then Newton steps
(``make_packing(minimizer="newton")``), or FIRE with a control per domain of 1024 disks to
the same tolerance (16 domains at 2^14, 64 at 2^16: more than the default 8192 disks per
domain gives there, so the comparison sees the domains' effect where it is largest).
Newton ends in FIRE's own minimum; FIRE with domains ends in another minimum of the same
start, so its differences are of the size of the sample-to-sample scatter and only the
ensembles can agree. Compared over the seeds: the contact number Z of
the non-rattlers, the pressure p, the energy per disk E/N, the rattler fraction and the
continuum sound speeds v_L(0), v_T(0) of the static moduli (``statics.elasticity.moduli``,
means over x and y).

The seeds are paired (the same start), so the test is on the per-seed differences
d = Newton - FIRE: their mean against its standard error se_d = sd(d)/sqrt(n), with the
p-value of the paired t-test (``scipy.stats.ttest_rel``; 1 where every difference is 0).

The criterion, per quantity: |mean d| <= max(t_c se_d, 0.1 se_FIRE), se_FIRE the standard
error of the FIRE ensemble mean. The first bound asks that the differences be consistent
with zero: t_c is the two-sided 5 % critical value of Student's t with n - 1 degrees of
freedom, Bonferroni-corrected for the six quantities (t_c = 3.64 for 8 seeds; a plain
3 se_d would raise a false alarm in ~2 % of quantities, ~11 % of runs of six). The second
is the floor for the case where the two minimisers end in the same minimum in every seed:
the differences are then of the size of the residual forces (1e-9 and below), se_d is of
that size too, and a systematic offset of that order (Newton ends further below the
tolerance than FIRE) is real but immaterial: a bias under a tenth of the statistical error
of the ensemble mean cannot show in any average over these seeds. A physical change fails
both: a shift of p, Z or v by a fraction of the sample-to-sample scatter that repeats over
the seeds is many se_d and more than 0.1 se_FIRE (``test_the_criterion_sees_a_shift``).

``-m validate`` runs 8 seeds at N = 2^14 and 2^16 (phi = 0.9), printing the table of
BENCHMARKS.md section 1; the default suite runs 3 seeds at N = 1024.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from granular_sound.jamming.fire import FireParams
from granular_sound.jamming.packing import analyse, make_packing
from granular_sound.statics.elasticity import moduli

QUANTITIES = ("z", "pressure", "energy", "rattler_fraction", "v_l", "v_t")
LABELS = {"z": "Z (non-rattlers)", "pressure": "pressure p (k_n)", "energy": "E/N (k_n d0^2)",
          "rattler_fraction": "rattler fraction", "v_l": "v_L(0) (d0/t0)",
          "v_t": "v_T(0) (d0/t0)"}


def measure(n: int, seed: int, minimizer: str, domain_disks: int = 0) -> dict:
    """The compared quantities of one packing, and what making it took."""
    t0 = time.perf_counter()
    params = FireParams(domain_disks=domain_disks) if domain_disks else None
    pk = make_packing(n, seed=seed, minimizer=minimizer, fire_params=params)
    wall = time.perf_counter() - t0
    st = analyse(pk)
    assert st.jammed(1e-9), (n, seed, minimizer)
    m = moduli(pk, st)
    return {"z": st.z, "pressure": st.pressure, "energy": st.energy,
            "rattler_fraction": st.n_rattlers / n, "v_l": m["v_l"], "v_t": m["v_t"],
            "wall_time": wall, "max_force": st.max_force,
            "fire_iterations": int(pk.metadata["iterations"])}


def paired_table(fire: list[dict], newton: list[dict]) -> dict:
    """Per quantity: the means and standard errors of both, the paired difference, its
    standard error, the paired t-test's p-value and the test's bound."""
    from scipy import stats

    out = {}
    k = len(fire)
    t_c = float(stats.t.ppf(1.0 - 0.05 / (2 * len(QUANTITIES)), k - 1))
    for q in QUANTITIES:
        a = np.array([r[q] for r in fire], dtype=float)
        b = np.array([r[q] for r in newton], dtype=float)
        d = b - a
        se = {name: float(np.std(x, ddof=1) / math.sqrt(k)) for name, x in
              (("fire", a), ("newton", b), ("diff", d))}
        p = 1.0 if not np.any(d) else float(stats.ttest_rel(b, a).pvalue)
        if math.isnan(p):  # every difference equal and non-zero: se_d = 0
            p = 0.0
        out[q] = {"fire": float(a.mean()), "fire_se": se["fire"], "newton": float(b.mean()),
                  "newton_se": se["newton"], "diff": float(d.mean()), "diff_se": se["diff"],
                  "p": p, "bound": max(t_c * se["diff"], 0.1 * se["fire"])}
    return out


def _format(n: int, seeds, table: dict, fire, newton, name: str = "Newton") -> str:
    lines = [f"N = {n}, seeds {seeds[0]}..{seeds[-1]} (phi = 0.9): {name} - FIRE, paired",
             f"{'quantity':20s} {'FIRE mean +- se':>26s} {name + ' mean +- se':>26s} "
             f"{'difference +- se':>24s} {'p':>7s} {'bound':>9s}"]
    for q, r in table.items():
        lines.append(f"{LABELS[q]:20s} {r['fire']:14.7g} +- {r['fire_se']:<8.2g} "
                     f"{r['newton']:14.7g} +- {r['newton_se']:<8.2g} "
                     f"{r['diff']:11.3g} +- {r['diff_se']:<9.2g} {r['p']:7.3g} "
                     f"{r['bound']:9.2g}")
    for who, rs in (("FIRE", fire), (name, newton)):
        lines.append(f"{who}: wall time per packing {np.mean([r['wall_time'] for r in rs]):.2f}"
                     f" s (mean), FIRE iterations {np.mean([r['fire_iterations'] for r in rs]):.0f}"
                     f" (mean), max |F| <= {max(r['max_force'] for r in rs):.2g}")
    return "\n".join(lines)


def check(n: int, seeds, capsys=None, other: str = "newton", domain_disks: int = 0) -> dict:
    """FIRE against ``other`` ("newton" or "domain-fire" with ``domain_disks``) over
    ``seeds``: the paired table, asserted within its bounds."""
    fire = [measure(n, s, "fire") for s in seeds]
    newton = [measure(n, s, other, domain_disks) for s in seeds]
    table = paired_table(fire, newton)
    name = "Newton" if other == "newton" else f"domains of {domain_disks}"
    text = _format(n, list(seeds), table, fire, newton, name)
    if capsys is not None:
        with capsys.disabled():
            print("\n" + text)
    bad = [q for q, r in table.items() if not abs(r["diff"]) <= r["bound"]]
    assert not bad, f"{name} - FIRE beyond the bound for {bad}:\n{text}"
    return table


@pytest.mark.validate
@pytest.mark.parametrize("n", [2**14, 2**16])
def test_newton_finish_keeps_the_physics(n, capsys):
    check(n, range(8), capsys)


@pytest.mark.validate
@pytest.mark.parametrize("n", [2**14, 2**16])
def test_fire_with_domains_keeps_the_physics(n, capsys):
    check(n, range(8), capsys, "domain-fire", 1024)


def test_fire_with_domains_keeps_the_physics_small():
    """The same at N = 2048 over 4 seeds, 8 domains of 256 disks (the quick form)."""
    table = check(2048, range(4), other="domain-fire", domain_disks=256)
    assert table["z"]["fire"] > 4.0


def test_newton_finish_keeps_the_physics_small():
    """The same comparison at N = 1024 over 3 seeds (the default suite's quick form)."""
    table = check(1024, range(3))
    assert table["z"]["fire"] > 4.0 and table["pressure"]["fire"] > 0


def test_the_criterion_sees_a_shift():
    """A shift of the Newton pressures by the FIRE scatter, the same in every seed, fails."""
    rng = np.random.default_rng(0)
    fire = [{q: 1.0 + 0.01 * rng.standard_normal() for q in QUANTITIES} for _ in range(8)]
    newton = [dict(r) for r in fire]
    same = paired_table(fire, newton)
    assert all(r["diff"] == 0.0 and r["p"] == 1.0 for r in same.values())
    for r in newton:
        r["pressure"] += 0.01 + 1e-4 * rng.standard_normal()
    table = paired_table(fire, newton)
    assert abs(table["pressure"]["diff"]) > table["pressure"]["bound"]
    assert table["pressure"]["p"] < 1e-6
    assert all(abs(table[q]["diff"]) <= table[q]["bound"] for q in QUANTITIES
               if q != "pressure")
