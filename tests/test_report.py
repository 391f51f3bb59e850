"""The study report's numbers: standard errors over samples, decision rules, the dip and
the low-Omega exponent, on synthetic fits with known answers."""

import json
import math

import numpy as np
import pytest
import xarray as xr

from granular_sound.study.claims import dip_statistics, low_omega_exponent, measure_claims
from granular_sound.study.config import StudyConfig
from granular_sound.study.report import mean_moduli, write_report
from granular_sound.study.verdicts import (
    NOT_REPRODUCED,
    NOT_RESOLVED,
    REPRODUCED,
    Check,
    FitTable,
    Rule,
    decide,
    family_z,
    jackknife_stderr,
    propagated_stderr,
    rounding_sd,
)

V0 = {"L": 0.8, "T": 0.3}
EPS = np.array([0.0, 0.2, 1.0])
OM_DIP, DEPTH, CURV = 0.04, 0.03, 0.01  # v_L(Omega) = v0 (1 - D + c ln^2(Omega/Omega_dip))
OM_L = np.geomspace(0.006, 2.0, 16)  # the L frequencies at eps = 0


def _v_shape(depth):
    return 1.0 - depth + CURV * np.log(OM_L / OM_DIP) ** 2


K = OM_L / (V0["L"] * _v_shape(DEPTH))  # wave numbers: v_L(eps = 0) has its dip at OM_DIP


def _truth(expo0=3.0):
    """Noise-free Omega, Gamma [eps, pol, k]: the dip's depth falls as D (1 - eps), and
    Gamma = 0.05 Omega^expo0 + eps Omega^2 / 2."""
    om = np.empty((EPS.size, 2, K.size))
    for ie, e in enumerate(EPS):
        for ip, pol in enumerate("LT"):
            om[ie, ip] = V0[pol] * _v_shape(DEPTH * (1 - e)) * K
    ga = 0.05 * om**expo0 + 0.5 * EPS[:, None, None] * om**2
    return om, ga


def _dataset(om, ga, n_samples, rel_err=1e-7):
    d3 = ("eps", "pol", "k")
    shape = om.shape
    return xr.Dataset(
        {
            "fit_omega": (d3, om), "fit_gamma": (d3, ga),
            "fit_omega_err": (d3, rel_err * om), "fit_gamma_err": (d3, rel_err * ga),
            "fit_corr": (d3, np.zeros(shape)), "fit_ok": (d3, np.ones(shape, dtype=bool)),
            "fit_reason": (d3, np.full(shape, "", dtype=object)),
            "n_samples": (d3, np.full(shape, n_samples)),
        },
        coords={"eps": EPS, "pol": ["L", "T"], "k": K},
    )


def _study(n_samples=4, noise=0.05, expo0=3.0, seed=1):
    """(full dataset, moduli, replicates, per-sample ln Gamma) of a synthetic study: each
    sample's Gamma is the truth times exp(noise * N(0, 1)); the ensemble and each
    delete-one replicate take the geometric mean (so the exponent is linear in the samples)."""
    rng = np.random.default_rng(seed)
    om, ga = _truth(expo0)
    lng = np.log(ga)[None] + noise * rng.standard_normal((n_samples,) + ga.shape)
    mods = [{"v_l": V0["L"], "v_t": V0["T"]} for _ in range(n_samples)]
    full = _dataset(om, np.exp(lng.mean(0)), n_samples)
    reps = [(_dataset(om, np.exp(np.delete(lng, i, 0).mean(0)), n_samples - 1),
             mean_moduli(mods[:i] + mods[i + 1:])) for i in range(n_samples)]
    return full, mean_moduli(mods), reps, lng


def _claims(full, mod, reps):
    return measure_claims(full, mod, StudyConfig(), 2 * math.pi / K[0], reps)


def _check(claims, claim_start, name_start):
    c = next(c for c in claims if c["claim"].startswith(claim_start))
    return c, next(x for x in c["checks"] if x["name"].startswith(name_start))


# ------------------------------------------------------------------ standard errors
def test_jackknife_of_a_mean_is_the_standard_error_of_the_mean():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    loo = [np.delete(x, i).mean() for i in range(x.size)]
    assert jackknife_stderr(loo) == pytest.approx(0.6454972243679028, rel=1e-12)
    assert jackknife_stderr(loo) == pytest.approx(x.std(ddof=1) / 2.0, rel=1e-12)
    assert math.isnan(jackknife_stderr([1.0]))
    assert math.isnan(jackknife_stderr([1.0, math.nan, 2.0]))


def test_mean_moduli_standard_error():
    mod = mean_moduli([{"v_l": 0.7, "v_t": 0.3}, {"v_l": 0.8, "v_t": 0.3}])
    assert mod["v_l"] == pytest.approx(0.75)
    assert mod["v_l_stderr"] == pytest.approx(0.05)  # s = 0.0707, s / sqrt(2)
    assert mod["v_t_stderr"] == 0.0
    assert math.isnan(mean_moduli([{"v_l": 0.7, "v_t": 0.3}])["v_l_stderr"])


def test_delta_method_of_a_linear_statistic():
    om, ga = _truth()
    ds = _dataset(om, ga, 1)
    ds["fit_omega_err"][:] = 0.003
    ds["fit_gamma_err"][:] = 0.002
    ds["fit_corr"][:] = 0.5
    table = FitTable.from_dataset(ds, {"v_l": 0.8, "v_t": 0.3, "v_l_stderr": 0.01})

    def stats(t):
        return {"lin": t.omega[0, 0, 3] + 2.0 * t.gamma[0, 0, 3] - 3.0 * t.v0["L"],
                "sum": float(t.omega[:, 1, :].sum())}

    se = propagated_stderr(stats, table)
    var = 0.003**2 + 4 * 0.002**2 + 2 * 0.5 * 2.0 * 0.003 * 0.002 + 9 * 0.01**2
    assert se["lin"] == pytest.approx(math.sqrt(var), rel=1e-6)
    assert se["sum"] == pytest.approx(0.003 * math.sqrt(EPS.size * K.size), rel=1e-6)


def test_rounding_and_family_factors():
    assert rounding_sd(0.47, 2) == pytest.approx(0.005 / math.sqrt(3))
    assert rounding_sd(4e-2, 1) == pytest.approx(0.005 / math.sqrt(3))
    assert family_z(1) == pytest.approx(2.0)
    assert family_z(10) == pytest.approx(2.8376, abs=1e-3)


# ------------------------------------------------------------------ decision rules
@pytest.mark.parametrize("value, se, verdict", [
    (0.439, 0.012, NOT_REPRODUCED),  # 0.031 > 2 sqrt(0.012^2 + 0.0029^2) = 0.0247
    (0.455, 0.012, REPRODUCED),
    (0.439, 0.02, REPRODUCED),  # 0.031 < 0.0404
    (0.439, math.nan, NOT_RESOLVED),
])
def test_equal_rule_with_the_papers_rounding(value, se, verdict):
    c = decide(Check("k_T^IR(1)", value, Rule("equal", 0.47, ref_sd=rounding_sd(0.47, 2)),
                     stderr=se))
    assert c.verdict == verdict
    if math.isfinite(se):
        assert c.tolerance == pytest.approx(2 * math.hypot(se, 0.005 / math.sqrt(3)))


def test_one_sided_rules():
    def v(kind, x, se, **kw):
        return decide(Check("x", x, Rule(kind, 0.0, **kw), stderr=se)).verdict

    assert v("greater", 0.05, 0.02) == REPRODUCED
    assert v("greater", 0.03, 0.02) == NOT_RESOLVED
    assert v("greater", -0.05, 0.02) == NOT_REPRODUCED
    assert v("greater", math.inf, math.nan) == REPRODUCED
    assert v("not_greater", 0.03, 0.02) == REPRODUCED
    assert v("not_greater", 0.05, 0.02) == NOT_REPRODUCED
    assert v("not_greater", -0.01, 0.02, max_tolerance=0.03) == NOT_RESOLVED  # 0.04 > 0.03
    assert v("within", 3.3, 0.2, ref_hi=3.0) == REPRODUCED
    assert v("within", 3.5, 0.2, ref_hi=3.0) == NOT_REPRODUCED


# ------------------------------------------------------------------ dip and exponent
def test_dip_of_a_parabola_in_log_omega():
    v = V0["L"] * _v_shape(DEPTH)
    d = dip_statistics(OM_L[::-1], v[::-1], V0["L"])  # any order
    assert d["omega"] == pytest.approx(OM_DIP, rel=1e-9)
    assert d["depth"] == pytest.approx(DEPTH, rel=1e-9)
    assert d["rise"] == pytest.approx(CURV * np.log(OM_L[-1] / OM_DIP) ** 2, rel=1e-9)
    # the band edge bending down at high Omega is not the dip: the first minimum is
    bent = v.copy()
    bent[-1] = 0.5 * v.min()
    assert dip_statistics(OM_L, bent, V0["L"])["omega"] == pytest.approx(OM_DIP, rel=1e-9)
    # a rising phase speed: the minimum is the first mode, no position
    up = dip_statistics(OM_L, V0["L"] * (1 + 0.1 * OM_L), V0["L"])
    assert math.isnan(up["omega"]) and up["i_min"] == 0 and up["depth"] < 0


def test_exponent_and_its_regression_error_from_known_noise():
    """Gamma = Omega^3 exp(sigma N(0,1)) on 8 points: the regression error matches the
    spread of the exponent over repeats (sigma / sqrt(S_xx)) and covers 3."""
    rng = np.random.default_rng(3)
    om = np.geomspace(0.005, 0.04, 8)
    sigma = 0.1
    sxx = float(np.sum((np.log(om) - np.log(om).mean()) ** 2))
    fits = [low_omega_exponent(om, om**3 * np.exp(sigma * rng.standard_normal(om.size)))
            for _ in range(400)]
    p = np.array([f[0] for f in fits])
    se = np.array([f[1] for f in fits])
    assert p.std() == pytest.approx(sigma / math.sqrt(sxx), rel=0.1)
    assert np.mean(se) == pytest.approx(sigma / math.sqrt(sxx), rel=0.1)
    assert np.mean(np.abs(p - 3) <= 2 * se) > 0.9
    assert math.isnan(low_omega_exponent(om[:2], om[:2] ** 3)[0])


# ------------------------------------------------------------------ claims end to end
@pytest.fixture(scope="module")
def synthetic():
    full, mod, reps, lng = _study()
    return _claims(full, mod, reps), lng


def test_exponent_claim_recovers_three_with_the_jackknife_error(synthetic):
    claims, lng = synthetic
    om, _ = _truth()
    c, x = _check(claims, "low-Omega attenuation exponent of Gamma_L", "exponent at eps=0")
    low = om[0, 0] <= OM_DIP  # all below the IR limit in this model
    assert x["n_points"] == int(low.sum()) >= 3
    # the ensemble exponent is the mean of the samples' exponents, and its jackknife error
    # their standard error (the statistic is linear in ln Gamma)
    per = [np.polyfit(np.log(om[0, 0, low]), lng[s, 0, 0, low], 1)[0] for s in range(4)]
    assert x["value"] == pytest.approx(np.mean(per), rel=1e-9)
    assert x["stderr_samples"] == pytest.approx(np.std(per, ddof=1) / 2.0, rel=1e-6)
    assert x["stderr"] == max(x["stderr_samples"], x["stderr_regression"], x["stderr_fit"])
    assert abs(x["value"] - 3.0) <= 2 * x["stderr"]
    assert x["verdict"] == REPRODUCED and x["tolerance"] == pytest.approx(2 * x["stderr"])
    # eps = 1: Gamma ~ Omega^2 below Omega = 0.04 (the viscous term dominates)
    _, x1 = _check(claims, "low-Omega attenuation exponent of Gamma_L", "exponent at eps=1")
    assert abs(x1["value"] - 2.0) < 0.05 and x1["verdict"] == REPRODUCED
    assert c["verdict"] == REPRODUCED


def test_exponent_claim_refuses_a_wrong_law():
    full, mod, reps, _ = _study(expo0=2.0)
    c, x = _check(_claims(full, mod, reps), "low-Omega attenuation exponent of Gamma_L",
                  "exponent at eps=0")
    assert abs(x["value"] - 2.0) < 3 * x["stderr"]
    assert x["verdict"] == NOT_REPRODUCED and c["verdict"] == NOT_REPRODUCED


def test_dip_claim_finds_the_position_and_depth(synthetic):
    claims, _ = synthetic
    c, pos = _check(claims, "sound-softening dip in v_L", "position Omega_dip at eps=0")
    _, depth = _check(claims, "sound-softening dip in v_L", "depth 1 - v_min/v(0) at eps=0")
    assert pos["value"] == pytest.approx(OM_DIP, rel=1e-9)  # Omega carries no noise here
    assert depth["value"] == pytest.approx(DEPTH, rel=1e-9)
    assert pos["verdict"] == depth["verdict"] == REPRODUCED
    _, gone = _check(claims, "sound-softening dip in v_L", "depth at eps=1")
    assert gone["value"] == pytest.approx(0.0, abs=1e-6) and gone["verdict"] == REPRODUCED
    _, mid = _check(claims, "sound-softening dip in v_L", "depth at eps=0.2")
    assert mid["value"] == pytest.approx(0.8 * DEPTH, rel=1e-5) and not mid["counted"]
    assert c["verdict"] == REPRODUCED


def test_every_claim_carries_value_error_tolerance_and_verdict(synthetic, tmp_path):
    claims, _ = synthetic
    assert len(claims) == 14
    for c in claims:
        assert c["verdict"] in (REPRODUCED, NOT_REPRODUCED, NOT_RESOLVED)
        assert c["n_samples"] == 4
        for key in ("value", "stderr", "stderr_method", "expected", "tolerance", "criterion"):
            assert key in c
        if c["decisive"]:
            assert c["value"] is not None and c["stderr"] is not None, c["claim"]
        for x in c["checks"]:
            assert x["verdict"] in (REPRODUCED, NOT_REPRODUCED, NOT_RESOLVED, "")
    json.dumps(claims, allow_nan=False)
    cfg = StudyConfig(samples=4)
    mod = {"v_l": 0.8, "v_t": 0.3, "v_l_stderr": 0.0, "v_t_stderr": 0.0}
    out = tmp_path / "report.md"
    write_report(out, cfg, claims, mod, 2 * math.pi / K[0], ["fig2"])
    text = out.read_text()
    table = text.split("## Verdicts")[1].split("\n\n")[1].splitlines()[2:]
    assert len(table) == 14
    for row, c in zip(table, claims, strict=True):
        cells = [x.strip() for x in row.strip("|").split("|")]
        assert len(cells) == 6 and cells[4].startswith(c["verdict"])
        if c["decisive"]:
            assert "+-" in cells[2] and cells[3] != "-"


def test_a_statistic_some_replicate_lacks_is_not_resolved():
    full, mod, reps, _ = _study()
    ds = reps[2][0]
    om = ds["fit_omega"].values.copy()
    om[0, 0] = V0["L"] * (1 + 0.1 * K) * K  # without sample 2: a rising v_L, no dip
    reps[2] = (ds.assign(fit_omega=(("eps", "pol", "k"), om)), reps[2][1])
    _, pos = _check(_claims(full, mod, reps), "sound-softening dip in v_L",
                    "position Omega_dip at eps=0")
    assert pos["value"] == pytest.approx(OM_DIP, rel=1e-9)
    assert pos["stderr_samples"] is None and pos["verdict"] == NOT_RESOLVED
    assert "without sample s2" in pos["reason"]


def test_one_sample_falls_back_to_the_fit_covariance():
    om, ga = _truth()
    ds = _dataset(om, ga, 1, rel_err=1e-3)
    claims = _claims(ds, {"v_l": V0["L"], "v_t": V0["T"]}, [])
    _, x = _check(claims, "k_L^IR(eps = 1)", "k_L^IR(1)")
    assert x["stderr_samples"] is None and x["stderr"] == x["stderr_fit"] > 0
    assert x["stderr_method"] == "fit covariance; no error over samples: one sample"
