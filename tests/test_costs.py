"""The study's cost model (study/costs.py): its arithmetic, the integrator it chooses, the
estimate of ``reproduce --estimate``, and the model a study folder keeps."""

from __future__ import annotations

import json
import math
import time

import pytest

from granular_sound.cli.main import main
from granular_sound.dynamics.implicit import choose_integrator
from granular_sound.errors import InputError
from granular_sound.study import costs as costs_mod
from granular_sound.study.config import StudyConfig, box_length, preset
from granular_sound.study.costs import (
    COSTS_NAME,
    ClusterPlan,
    CostModel,
    cluster_plan,
    estimate,
    format_estimate,
    list_builds,
    schedule,
)
from granular_sound.study.tasks import block_steps, study_timestep


def hand_model(**kw) -> CostModel:
    """Round numbers, so every projection below can be worked out by hand."""
    base = dict(n_step=1000, explicit={"4": {"undamped": 1e-8, "damped": 2e-8, "record": 5e-8}},
                cn_nb=4, cn_step=0.01, cn_factor=0.1, fire_n=1000, fire_iteration=1e-8,
                moduli_n=1000, moduli_direct=0.5, moduli_iterative=1e-4, task_fixed=0.5,
                task_per_disk=1e-6, startup=10.0, analysis_fixed=20.0,
                analysis_per_value=1e-7, cn_step_exponent=1.2, cn_factor_exponent=1.5)
    return CostModel(**{**base, **kw})


#: Nonlinear costs of hand_model(nonlinear=NL): one mode's step 1.5x a block of four's.
NL = {"undamped": 1.5e-8, "damped": 3e-8, "record": 2e-8, "rebuild": 4e-7}


def mini_config(**kw) -> StudyConfig:
    base = dict(n=64, samples=1, eps=[0.0, 0.5], k_indices=[1, 2], t_min=40.0, t_cap=40.0,
                periods=1.0, samples_per_period=8, fig1=False)
    return StudyConfig(**{**base, **kw}).validate()


# ------------------------------------------------------------------- the arithmetic
def test_largest_task_holds_the_factorisation_where_a_block_may_take_crank_nicolson():
    from granular_sound.dynamics.implicit import factor_bytes_estimate
    from granular_sound.resources import MATRIX_BYTES_PER_DISK

    n = 2**18
    auto = preset("medium")
    verlet = StudyConfig(**{**auto.to_dict(), "integrator": "verlet"})
    cn = StudyConfig(**{**auto.to_dict(), "integrator": "crank-nicolson"})
    assert auto.may_factorise() and cn.may_factorise() and not verlet.may_factorise()
    (a, _), (v, _), (c, _) = (x.memory_estimate() for x in (auto, verlet, cn))
    # the run of the longest block, with the record rule of memory_estimate
    from granular_sound.resources import moduli_bytes, run_bytes
    from granular_sound.study.config import V_L_BOUND, V_T_LOWER, block_times

    lx = box_length(n, 0.9)
    records = max(t / dt + 1 for t, dt in (block_times(auto.to_dict(), k, lx, V_L_BOUND,
                                                        V_T_LOWER) for k in auto.k_indices))
    run = run_bytes(n, 4, records)
    assert v == moduli_bytes(n, False) > run  # without a factor the moduli are the largest
    # D and B (CSR) and the factor of S beside the run, which counts the packing once
    assert a == c == pytest.approx(run + factor_bytes_estimate(n) + MATRIX_BYTES_PER_DISK * n)
    assert a > v
    nonlinear = StudyConfig(**{**auto.to_dict(), "nonlinear": True})
    assert not nonlinear.may_factorise() and nonlinear.memory_estimate()[0] == v


def _memory(monkeypatch, nbytes):
    """The memory the cluster rule sees, whatever this machine has."""
    monkeypatch.setattr(costs_mod, "available_memory",
                        lambda: (int(nbytes), "GRANULAR_SOUND_MEMORY"))


def test_local_cluster_has_no_more_workers_than_fit_in_memory(monkeypatch):
    cfg = preset("medium")
    big = costs_mod.PROCESS_BYTES + cfg.memory_estimate()[0]
    small = costs_mod.PROCESS_BYTES + cfg.memory_estimate(factorise=False)[0]
    assert small < big  # a Crank-Nicolson block holds its factorisation besides a run
    have = int(3 * big + 0.5 * small)  # three workers for any task, no room for a fourth
    _memory(monkeypatch, have)
    assert cluster_plan(cfg, cores=2) == ClusterPlan(2, (have // 2,) * 2, 2, "")
    assert cluster_plan(cfg, 3) == ClusterPlan(3, (have // 3,) * 3, 3, "")  # asked for
    plan = cluster_plan(cfg, cores=8)
    assert plan[:3] == (3, (have // 3,) * 3, 3) and not plan.mixed
    assert plan.note.startswith("3 worker(s), not 8") and "GRANULAR_SOUND_MEMORY" in plan.note
    with pytest.raises(InputError, match=r"workers = 4: .* at most 3 fit \(3 for the largest"):
        cluster_plan(cfg, 4)
    _memory(monkeypatch, 0.5 * big)
    assert cluster_plan(cfg, cores=8)[:3] == (1, (int(0.5 * big),), 1)  # never fewer than one


def test_cores_left_beside_the_factorising_workers_get_workers_for_the_other_tasks(monkeypatch):
    cfg = preset("medium")
    big = costs_mod.PROCESS_BYTES + cfg.memory_estimate()[0]
    small = costs_mod.PROCESS_BYTES + cfg.memory_estimate(factorise=False)[0]
    assert big / 3 < small < big
    have = int(2 * big + small + 0.5 * (big - small))  # room for 2 of one kind, 1 of the other
    _memory(monkeypatch, have)
    plan = cluster_plan(cfg, cores=8)  # 2 for any task, then 1 more for the others
    assert (plan.workers, plan.factorising) == (3, 2) and plan.mixed
    spare = (have - 2 * big - small) / 3
    assert plan.budgets == (int(big + spare),) * 2 + (int(small + spare),)
    assert have - 3 <= sum(plan.budgets) <= have
    assert plan.note.startswith("3 workers, not 8: 2 may run a block that holds a "
                                "Crank-Nicolson factorisation")
    assert cluster_plan(cfg, cores=3)[::2] == (3, 2)
    assert cluster_plan(cfg, cores=2) == ClusterPlan(2, (have // 2,) * 2, 2, "")
    with pytest.raises(InputError, match=r"workers = 4: .* at most 3 fit \(2 for the largest"):
        cluster_plan(cfg, 4)
    # a study that never factorises has one kind of worker, as many as fit
    verlet = StudyConfig(**{**cfg.to_dict(), "integrator": "verlet"})
    assert cluster_plan(verlet, cores=8)[::2] == (int(have // small), int(have // small))
    # the estimate sizes its cluster by the same rule unless told the workers
    monkeypatch.setattr(costs_mod.os, "cpu_count", lambda: 2)
    _memory(monkeypatch, big + 0.5 * small)
    est = estimate(cfg, hand_model(), block_steps=block_steps, timestep=study_timestep)
    assert est["workers"] == est["factorising_workers"] == 1
    assert est["workers_note"].startswith("1 worker(s)")
    assert "(1 worker(s), not" in format_estimate(est).splitlines()[0]
    _memory(monkeypatch, big + 1.2 * small)
    est = estimate(cfg, hand_model(), block_steps=block_steps, timestep=study_timestep)
    assert (est["workers"], est["factorising_workers"]) == (2, 1)
    told = estimate(mini_config(), hand_model(), block_steps=block_steps,
                    timestep=study_timestep, workers=2)
    assert told["workers"] == told["factorising_workers"] == 2 and told["workers_note"] == ""


def test_study_refuses_workers_that_do_not_fit_before_any_work(tmp_path, monkeypatch):
    from granular_sound.study.tasks import reproduce

    cfg = mini_config()
    per = costs_mod.PROCESS_BYTES + cfg.memory_estimate()[0]
    monkeypatch.setenv("GRANULAR_SOUND_MEMORY", str(int(1.5 * per)))
    with pytest.raises(InputError, match="workers = 2: .* at most 1 fit"):
        reproduce(cfg, tmp_path / "study", workers=2)
    assert not (tmp_path / "study").exists()


def test_explicit_steps_and_records_on_hand_numbers():
    m = hand_model()
    assert m.explicit_step(1000, 4, 0.0) == pytest.approx(1e-5, rel=1e-12)
    assert m.explicit_step(1000, 4, 0.2) == pytest.approx(2e-5, rel=1e-12)
    # N^1.05: 32 times the disks cost 32 * 32^0.05 = 37.46 times the step
    assert m.explicit_step(32000, 4, 0.2) == pytest.approx(2e-5 * 32**1.05, rel=1e-12)
    # w(nb) = 1 + 0.4 (nb - 1): a lone vector 1 / 2.2 of a block of four, eight 3.8 / 2.2
    assert m.explicit_step(1000, 1, 0.2) == pytest.approx(2e-5 / 2.2, rel=1e-12)
    assert m.explicit_step(1000, 8, 0.0) == pytest.approx(1e-5 * 3.8 / 2.2, rel=1e-12)
    # 100 steps of which 10 recorded: 100 x 1e-5 + 10 x 5e-5
    assert m.explicit_seconds(1000, 4, 0.0, 100, 10) == pytest.approx(1.5e-3, rel=1e-12)


def test_implicit_fire_moduli_and_analysis_on_hand_numbers():
    m = hand_model()
    assert m.implicit_step(8000, 4) == pytest.approx(0.01 * 8**1.2, rel=1e-12)
    assert m.implicit_step(1000, 1) == pytest.approx(0.01 / 2.2, rel=1e-12)
    assert m.factorisation(4000) == pytest.approx(0.1 * 8.0, rel=1e-12)  # 4^1.5
    assert m.implicit_seconds(4000, 4, 100) == pytest.approx(0.8 + 100 * 0.01 * 4**1.2)
    assert m.fire_iterations(2**18) == pytest.approx(29.8 * 2**(18 * 0.556), rel=1e-12)
    assert m.pack_seconds(1000) == pytest.approx(29.8 * 1000**0.556 * 1000 * 1e-8)
    # FIRE with domains, which auto takes from 2^17 disks on
    from granular_sound.study.costs import DOMAIN_FIRE_EXPONENT, DOMAIN_FIRE_ITERATIONS

    assert m.fire_iterations(2**18, "auto") == pytest.approx(DOMAIN_FIRE_ITERATIONS)
    assert m.fire_iterations(2**21, "domain-fire") == pytest.approx(
        DOMAIN_FIRE_ITERATIONS * 8**DOMAIN_FIRE_EXPONENT)
    assert m.fire_iterations(2**16, "auto") == m.fire_iterations(2**16)
    assert m.fire_iterations(2**18, "fire") == m.fire_iterations(2**18)
    assert m.moduli_seconds(4000) == pytest.approx(0.5 * 8.0, rel=1e-12)  # direct, N^1.5
    assert m.moduli_seconds(200_000) == pytest.approx(20.0, rel=1e-12)  # AMG-CG, linear
    assert m.task_overhead(2000) == pytest.approx(0.502, rel=1e-12)
    assert m.analysis_seconds(1e6) == pytest.approx(20.1, rel=1e-12)


def test_nonlinear_steps_records_and_builds_on_hand_numbers():
    m = hand_model(nonlinear=NL)
    assert m.nonlinear_step(1000, 0.0) == pytest.approx(1.5e-5, rel=1e-12)
    assert m.nonlinear_step(1000, 0.2) == pytest.approx(3e-5, rel=1e-12)
    assert m.nonlinear_step(32000, 0.2) == pytest.approx(3e-5 * 32**1.05, rel=1e-12)
    assert m.nonlinear_record(1000) == pytest.approx(2e-5, rel=1e-12)
    assert m.list_build(1000) == pytest.approx(4e-4, rel=1e-12)
    # four modes, each its own trajectory: 4 x (100 x 3e-5 + 10 x 2e-5) + 5 builds x 4e-4
    assert m.nonlinear_seconds(1000, 4, 0.2, 100, 10, 5) == pytest.approx(0.0148, rel=1e-12)
    with pytest.raises(InputError, match="no nonlinear step costs"):
        hand_model().nonlinear_step(1000, 0.2)


def test_list_builds_follow_the_displacement_rule():
    cfg = mini_config(nonlinear=True, amplitude=0.05, skin=0.1)
    lx, v_l, v_t, dt, steps = 7.5, 0.78, 0.30, 0.1, 1000
    rate = 4 * 0.05 * dt / (math.pi * 0.1)  # builds per step of a mode that moves
    # k index 1: |A| / Omega = 0.05 / (v 2 pi / 7.5) = 0.077 (L), 0.199 (T): both > skin/2
    assert list_builds(cfg, 1, lx, v_l, v_t, dt, steps) == pytest.approx(
        1 + 4 * (1 + rate * steps), rel=1e-12)
    # k index 2: L 0.038 (its list holds), T 0.099 (rebuilt); two directions of each
    assert list_builds(cfg, 2, lx, v_l, v_t, dt, steps) == pytest.approx(
        1 + 2 * 1 + 2 * (1 + rate * steps), rel=1e-12)
    small = mini_config(nonlinear=True)  # |A| = 1e-3: the lists of the start serve
    assert list_builds(small, 1, lx, v_l, v_t, dt, steps) == 5.0


def test_nonlinear_estimate_is_the_linear_one_times_the_step_ratio():
    """Same blocks (the nonlinear study forces Verlet), each priced at nb nonlinear
    trajectories: without records, builds and set-up the simulate stage is nb u / c
    times the linear one's, here 4 x 1.5e-8 / 2e-8 = 3."""
    flat = dict(explicit={"4": {"undamped": 2e-8, "damped": 2e-8, "record": 0.0}},
                task_fixed=0.0, task_per_disk=0.0,
                nonlinear={"undamped": 1.5e-8, "damped": 1.5e-8, "record": 0.0,
                           "rebuild": 0.0})
    m = hand_model(**flat)
    kw = dict(block_steps=block_steps, timestep=study_timestep, workers=1)
    lin = estimate(mini_config(integrator="verlet"), m, **kw)
    nl = estimate(mini_config(nonlinear=True), m, **kw)
    assert [(b["dt"], b["n_steps"], b["n_records"]) for b in nl["blocks"]] == \
        [(b["dt"], b["n_steps"], b["n_records"]) for b in lin["blocks"]]
    stage_l = {s["name"]: s for s in lin["stages"]}
    stage_n = {s["name"]: s for s in nl["stages"]}
    assert "simulate (nonlinear)" in stage_n and "simulate (verlet)" not in stage_n
    assert "simulate (nonlinear)" not in stage_l
    ratio = stage_n["simulate (nonlinear)"]["seconds"] / stage_l["simulate (verlet)"]["seconds"]
    assert ratio == pytest.approx(3.0, rel=1e-12)
    # one worker, tasks back to back: the total grows by exactly the simulate stage's growth
    grow = stage_n["simulate (nonlinear)"]["seconds"] - stage_l["simulate (verlet)"]["seconds"]
    assert nl["total_seconds"] - lin["total_seconds"] == pytest.approx(grow, rel=1e-9)
    # a run of nb trajectories holds their lists and state besides the linear run's bytes
    assert (stage_n["simulate (nonlinear)"]["peak_memory_bytes"]
            - stage_l["simulate (verlet)"]["peak_memory_bytes"]) == pytest.approx(
        costs_mod.NONLINEAR_BYTES_PER_DISK_MODE * 64 * 4)
    text = format_estimate(nl)
    assert "| simulate (nonlinear) | 4 |" in text and "4 on the full contact law" in text
    # records, builds and the set-up on top, block by block as the model says
    m = hand_model(nonlinear=NL)
    cfg = mini_config(nonlinear=True)
    est = estimate(cfg, m, **kw)
    lx = box_length(64, cfg.phi, cfg.size_ratio, cfg.fraction_large)
    for b in est["blocks"]:
        assert b["dynamics"] == "nonlinear" and b["integrator"] == "verlet"
        builds = list_builds(cfg, b["k_index"], lx, est["v_l"], est["v_t"], b["dt"],
                             b["n_steps"])
        assert b["list_builds"] == builds == 5.0
        assert b["seconds"] == pytest.approx(
            m.nonlinear_seconds(64, 4, b["eps"], b["n_steps"], b["n_records"] - 1, builds)
            + m.task_overhead(64), rel=1e-12)
    # a model without nonlinear costs (format_version 1) cannot price them
    with pytest.raises(InputError, match="remove its costs.json"):
        estimate(cfg, hand_model(), **kw)


def test_json_round_trip_and_refusals(tmp_path):
    m = hand_model(notes={"load_average": 1.5})
    again = CostModel.from_json(m.to_json())
    assert again == m
    path = m.save(tmp_path / COSTS_NAME)
    assert CostModel.load(path) == m
    d = m.to_dict()
    for bad, match in (({**d, "cn_step": -1.0}, "cn_step"),
                       ({**d, "speed": 0.0}, "speed"),
                       ({**d, "extra": 1}, "unknown"),
                       ({k: v for k, v in d.items() if k != "cn_factor"}, "missing"),
                       ({**d, "format": "other"}, "format"),
                       ({**d, "explicit": {"4": {"damped": 1e-8}}}, "explicit"),
                       ({**d, "n_step": 10.5}, "n_step")):
        with pytest.raises(InputError, match=match):
            CostModel.from_dict(bad)
    (tmp_path / "nan.json").write_text(m.to_json().replace('"cn_step": 0.01', '"cn_step": NaN'))
    with pytest.raises(InputError, match="cn_step"):
        CostModel.load(tmp_path / "nan.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="broken.json"):
        CostModel.load(tmp_path / "broken.json")
    # the nonlinear costs: stored and read back; exactly the four keys, or none
    m = hand_model(nonlinear=NL)
    assert CostModel.from_json(m.to_json()) == m and m.to_dict()["format_version"] == 2
    for bad in ({"damped": 1e-8}, {**NL, "rebuild": -1.0}, {**NL, "other": 0.0}):
        with pytest.raises(InputError, match="nonlinear"):
            CostModel.from_dict({**m.to_dict(), "nonlinear": bad})
    # a file of format_version 1 (before the nonlinear costs) reads with none
    old = {k: v for k, v in hand_model().to_dict().items() if k != "nonlinear"}
    old["format_version"] = 1
    assert CostModel.from_dict(old) == hand_model()
    with pytest.raises(InputError, match="nonlinear"):
        CostModel.from_dict({**old, "nonlinear": NL})
    for version in (3, 0, None, True):
        with pytest.raises(InputError, match="format_version"):
            CostModel.from_dict({**old, "format_version": version})


# ------------------------------------------------------------------ the choice
def test_choose_integrator_takes_whichever_path_the_model_makes_cheaper():
    n, n_exp, n_imp = 1000, 10_000, 1000
    # explicit: 10000 x 2e-5 + 1000 records x 5e-5 = 0.25 s (damped, every 10th recorded)
    explicit = hand_model().explicit_seconds(n, 4, 0.2, n_exp, n_exp // 10)
    assert explicit == pytest.approx(0.25)
    # implicit: factor + 1000 steps x cn_step; just below and just above the explicit run
    cheap = hand_model(cn_step=2.4e-4, cn_factor=0.009)  # 0.249 s
    dear = hand_model(cn_step=2.4e-4, cn_factor=0.011)  # 0.251 s
    kw = dict(nb=4, eps=0.2, sample_every=10)
    assert choose_integrator(n, n_exp, n_imp, cheap, **kw) == "crank-nicolson"
    assert choose_integrator(n, n_exp, n_imp, dear, **kw) == "verlet"
    # the records count: recording every step makes the explicit run 0.7 s
    assert choose_integrator(n, n_exp, n_imp, hand_model(cn_step=6e-4, cn_factor=0.05),
                             nb=4, eps=0.2, sample_every=1) == "crank-nicolson"
    # without a model: the fixed constants (at 2^18 the factorisation = 9000 explicit steps,
    # an implicit step 50): 9000 + 50 x 200 < 20000 < 9000 + 50 x 230
    assert choose_integrator(2**18, 20_000, 200, eps=0.2) == "crank-nicolson"
    assert choose_integrator(2**18, 20_000, 230, eps=0.2) == "verlet"


def test_implicit_steps_per_period_makes_the_unmapped_weight_decay():
    from granular_sound.dynamics.implicit import (
        MIN_DECAY,
        STEPS_PER_PERIOD,
        implicit_steps_per_period,
    )

    # strong damping or a short period: the accuracy floor
    assert implicit_steps_per_period(1.0, 0.1) == STEPS_PER_PERIOD
    # weak damping of a long wave: X = eps s^2 Omega_L / pi = MIN_DECAY exactly
    for eps, omega in ((0.02, 0.0404), (0.2, 0.0101), (0.05, 0.003)):
        s = implicit_steps_per_period(eps, omega)
        assert s > STEPS_PER_PERIOD
        assert eps * s**2 * omega / math.pi == pytest.approx(MIN_DECAY, rel=1e-12)
    # the measured miss (N = 65536, eps 0.02, k index 2: X = 0.31 at its step) gets 62
    assert implicit_steps_per_period(0.02, 0.0404) == pytest.approx(62.4, abs=0.1)
    assert implicit_steps_per_period(0.0, 0.5) == math.inf  # undamped: never
    with pytest.raises(InputError, match="eps = -0.1"):
        implicit_steps_per_period(-0.1, 0.5)
    with pytest.raises(InputError, match="frequency 0"):
        implicit_steps_per_period(0.2, 0.0)


def test_block_steps_takes_the_decay_rule_and_verlet_at_eps_0():
    free = hand_model(cn_step=1e-12, cn_factor=0.0)
    cfg = preset("medium").to_dict() | {"integrator": "auto"}
    period_l = 2 * math.pi / 0.0101  # k index 1 of N = 2^18
    t_max = 8 * 2 * math.pi / (0.305 * 0.0101 / 0.78)
    # eps 1: 30 steps per period; eps 0.2: 40 (X = 1); eps 0: Verlet whatever it costs
    assert block_steps(cfg, 1.0, t_max, 1.0, period_l, free) == (20.7, 1, "crank-nicolson")
    dt, every, scheme = block_steps(cfg, 0.2, t_max, 1.0, period_l, free)
    assert scheme == "crank-nicolson" and dt == pytest.approx(period_l / 39.4, rel=1e-2)
    assert dt <= period_l / 39.4  # rounded down to 3 digits
    assert block_steps(cfg, 0.0, t_max, 1.0, period_l, free)[2] == "verlet"
    # asked for by name at eps = 0, it runs at STEPS_PER_PERIOD
    named = cfg | {"integrator": "crank-nicolson"}
    assert block_steps(named, 0.0, t_max, 1.0, period_l) == (20.7, 1, "crank-nicolson")


def test_block_steps_follows_the_model():
    cfg = preset("tiny").to_dict() | {"integrator": "auto"}
    args = (cfg, 0.2, 600.0, 0.5, 100.0)
    assert block_steps(*args, hand_model(cn_step=1e-9, cn_factor=0.0))[2] == "crank-nicolson"
    assert block_steps(*args, hand_model(cn_step=1.0))[2] == "verlet"
    dt, every, scheme = block_steps(*args, hand_model(cn_step=1e-9, cn_factor=0.0))
    assert every == 1 and dt == block_steps(cfg | {"integrator": "crank-nicolson"},
                                            *args[1:])[0]


# ------------------------------------------------------------------ the projection
def test_schedule_of_hand_jobs():
    jobs = [("a", 3.0, ()), ("b", 1.0, ()), ("c", 2.0, ("a",)), ("d", 1.0, ())]
    t = schedule(jobs, 2)
    # b ends at 1, d (ready) takes that worker before c (waiting for a) can start
    assert t == {"a": (0.0, 3.0), "b": (0.0, 1.0), "d": (1.0, 2.0), "c": (3.0, 5.0)}
    assert schedule(jobs, 1) == {"a": (0.0, 3.0), "b": (3.0, 4.0), "c": (4.0, 6.0),
                                 "d": (6.0, 7.0)}  # one worker: in submission order
    with pytest.raises(InputError, match="workers"):
        schedule(jobs, 0)


def test_schedule_places_the_factorising_jobs_on_their_workers():
    jobs = [("f1", 4.0, ()), ("f2", 4.0, ()), ("v1", 1.0, ()), ("v2", 1.0, ()),
            ("v3", 1.0, ("f1",))]
    mixed = schedule(jobs, 2, 1, {"f1", "f2"})
    # worker 1 may not take f2: it runs v1, v2, waits for f1 to end, then takes v3
    assert mixed == {"f1": (0.0, 4.0), "v1": (0.0, 1.0), "v2": (1.0, 2.0),
                     "f2": (4.0, 8.0), "v3": (4.0, 5.0)}
    assert schedule(jobs, 2) == {"f1": (0.0, 4.0), "f2": (0.0, 4.0), "v1": (4.0, 5.0),
                                 "v2": (4.0, 5.0), "v3": (5.0, 6.0)}
    assert schedule(jobs, 2, 2, {"f1", "f2"}) == schedule(jobs, 2)
    # only the factorising workers left to run what is left: the others stop
    assert schedule([("f", 2.0, ()), ("g", 1.0, ("f",))], 3, 1, {"f", "g"}) == {
        "f": (0.0, 2.0), "g": (2.0, 3.0)}
    for bad in (0, 3, True):
        with pytest.raises(InputError, match="factorising workers"):
            schedule(jobs, 2, bad, {"f1"})
    with pytest.raises(ValueError, match="never finish"):
        schedule([("a", 1.0, ("missing",))], 2, 1, set())


def test_estimate_adds_up_on_a_hand_model():
    cfg = mini_config(samples=2)
    m = hand_model()
    est = estimate(cfg, m, block_steps=block_steps, timestep=study_timestep, workers=1)
    names = [s["name"] for s in est["stages"]]
    assert names[0] == "start-up" and names[-1] == "analysis + figures"
    assert {"pack", "moduli"} <= set(names)
    stage = {s["name"]: s for s in est["stages"]}
    assert stage["pack"]["seconds"] == pytest.approx(2 * (m.pack_seconds(64) + 0.5 + 64e-6))
    assert stage["moduli"]["seconds"] == pytest.approx(
        2 * (m.moduli_seconds(64) + m.task_overhead(64)))
    sims = [s for s in est["stages"] if s["name"].startswith("simulate")]
    assert sum(s["tasks"] for s in sims) == 2 * 2 * 2  # samples x eps x wave indices
    assert sum(s["seconds"] for s in sims) == pytest.approx(
        2 * sum(b["seconds"] for b in est["blocks"]))
    values = 2 * 4 * 8 * sum(b["n_records"] for b in est["blocks"])
    assert stage["analysis + figures"]["seconds"] == pytest.approx(m.analysis_seconds(values))
    # one worker: the tasks run back to back
    work = sum(s["seconds"] for s in est["stages"] if s["name"] not in
               ("start-up", "analysis + figures"))
    assert est["total_seconds"] == pytest.approx(10.0 + work + m.analysis_seconds(values))
    two = estimate(cfg, m, block_steps=block_steps, timestep=study_timestep, workers=2)
    assert two["total_seconds"] < est["total_seconds"]
    assert two["peak_memory_bytes"] > est["peak_memory_bytes"]  # one more process
    assert est["total_seconds_loaded"] is None
    # other work of load 3 on C cores: the one-process stages run (3 + 1) / C times
    # longer, the tasks of two workers (3 + 2) / C times (never faster than alone)
    loaded = estimate(cfg, m, block_steps=block_steps, timestep=study_timestep, workers=2,
                      background_load=3.0)
    c = loaded["cores"]
    alone = 10.0 + m.analysis_seconds(values)
    assert loaded["total_seconds_loaded"] == pytest.approx(
        alone * max(1, 4 / c) + (two["total_seconds"] - alone) * max(1, 5 / c))
    json.dumps(est)  # JSON-ready


def test_estimate_command_json_runs_in_seconds_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    t0 = time.perf_counter()
    code = main(["reproduce", "--preset", "tiny", "--estimate", "--json", "--out", str(out)])
    wall = time.perf_counter() - t0
    captured = capsys.readouterr()
    assert code == 0, captured.err
    est = json.loads(captured.out)
    assert wall < 45.0  # it times the kernels for a few seconds; no study runs
    assert not out.exists()
    assert isinstance(est["total_seconds"], float) and 0 < est["total_seconds"] < 3600
    assert isinstance(est["peak_memory_bytes"], float) and est["peak_memory_bytes"] > 1e8
    if est["background_load"] is not None:  # the load average, where the system has one
        assert est["total_seconds_loaded"] >= est["total_seconds"]
    assert est["peak_memory_bytes"] == max(s["peak_memory_bytes"] for s in est["stages"])
    for s in est["stages"]:
        assert {"name", "tasks", "seconds", "start_seconds", "end_seconds",
                "peak_memory_bytes"} <= set(s)
        assert 0 <= s["start_seconds"] <= s["end_seconds"] <= est["total_seconds"] + 1e-9
    assert est["stages"][-1]["end_seconds"] == pytest.approx(est["total_seconds"])
    assert len(est["blocks"]) == 3 * 5  # eps x wave indices of tiny
    m = CostModel.from_dict(est["cost_model"])  # the measured model, valid
    assert m.n_step > 4000 and m.measure_seconds < 40
    assert 1e-9 < m.explicit["4"]["damped"] < 1e-6  # s per step and disk (ns to us)
    assert set(m.nonlinear) == {"undamped", "damped", "record", "rebuild"}
    assert 1e-10 < m.nonlinear["damped"] < 1e-6 and 1e-10 < m.nonlinear["rebuild"] < 1e-4
    assert m.fire_iterations_measured > 500


def test_estimate_refuses_bad_input_before_any_work(tmp_path, capsys, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("measured before the input was checked")

    monkeypatch.setattr(costs_mod, "measure_costs", boom)
    monkeypatch.setenv("GRANULAR_SOUND_MEMORY", "20G")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text(mini_config().to_toml().replace("samples = 1", "samples = 0"))
    for args in (["--json"], ["--estimate", "--dump-config"],
                 ["--estimate", "--workers", "0"], ["--estimate", "--backend", "jax"],
                 ["--estimate", "--scheduler", "tcp://127.0.0.1:1"],
                 ["--estimate", "--config", str(bad_toml)],
                 ["--estimate", "--preset", "huge"],
                 # paper: a worker for any task 11.5 GB, for the others 7.95: 2 fit in 20 GB
                 ["--estimate", "--preset", "paper", "--workers", "3"]):
        code = main(["reproduce", *args, "--out", str(tmp_path / "st")])
        err = capsys.readouterr().err
        assert code == 2 and err.strip().count("\n") == 0 and err.startswith("error: "), \
            (args, err)
        if "paper" in args:  # refused for its workers, as reproduce would be
            assert err.startswith("error: workers = 3: ") and "at most 2 fit" in err, err
    assert not (tmp_path / "st").exists()


def test_estimate_uses_the_study_folders_model(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(costs_mod, "measure_costs", lambda **k: pytest.fail("measured"))
    hand_model(startup=123.0).save(tmp_path / COSTS_NAME)
    cfg = tmp_path / "mini.toml"
    cfg.write_text(mini_config().to_toml())
    code = main(["reproduce", "--config", str(cfg), "--estimate", "--json", "--out",
                 str(tmp_path), "--workers", "2"])
    est = json.loads(capsys.readouterr().out)
    assert code == 0 and est["workers"] == 2
    assert est["stages"][0]["seconds"] == 123.0  # the stored start-up, nothing measured
    assert est["cost_model"] == hand_model(startup=123.0).to_dict()


# ------------------------------------------------------------ the study folder's model
@pytest.fixture
def no_outputs(monkeypatch):
    """The study without its analysis and figures (not what these tests are about)."""
    import granular_sound.study.report as report

    monkeypatch.setattr(report, "write_outputs", lambda *a, **k: {})


def _schemes(root, cfg):
    import xarray as xr

    from granular_sound.study.layout import run_path

    out = {}
    for eps in cfg.eps:
        for k in cfg.k_indices:
            with xr.open_dataset(run_path(root, 0, eps, k), engine="h5netcdf") as ds:
                out[(eps, k)] = ds.attrs["scheme"]
    return out


def test_study_measures_once_stores_and_reuses_its_model(tmp_path, monkeypatch, no_outputs):
    from granular_sound.study.layout import run_path
    from granular_sound.study.tasks import reproduce

    calls = []
    cheap_cn = hand_model(cn_step=1e-9, cn_factor=0.0)

    def measured(**kw):
        calls.append(kw)
        return cheap_cn

    monkeypatch.setattr(costs_mod, "measure_costs", measured)
    monkeypatch.setattr(costs_mod, "_MEASURED", {})
    cfg = mini_config()
    root = tmp_path / "st"
    msgs = []
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=msgs.append)
    assert len(calls) == 1 and calls[0] == {"nb": 4}
    stored = root / COSTS_NAME
    assert CostModel.load(stored) == cheap_cn
    # as the model says, where eps allows it (eps 0: Verlet, ``implicit.MIN_DECAY``)
    assert _schemes(root, cfg) == {(0.0, 1): "verlet", (0.0, 2): "verlet",
                                   (0.5, 1): "crank-nicolson", (0.5, 2): "crank-nicolson"}
    # resume after a lost run: the stored model, not a new measurement, decides
    before = stored.read_text()
    run_path(root, 0, 0.5, 2).unlink()
    monkeypatch.setattr(costs_mod, "measure_costs", lambda **k: pytest.fail("re-measured"))
    monkeypatch.setattr(costs_mod, "_MEASURED", {})
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=msgs.append)
    assert stored.read_text() == before
    assert _schemes(root, cfg)[(0.5, 2)] == "crank-nicolson"
    assert sum("cost model: measured" in m and str(stored) in m for m in msgs) == 1


def test_stored_model_decides_every_block(tmp_path, no_outputs):
    """A model that makes the implicit step dear gives Verlet everywhere, read from the
    folder (a study resumed on another machine keeps the choices of the first)."""
    from granular_sound.study.tasks import reproduce

    cfg = mini_config()
    root = tmp_path / "st"
    root.mkdir()
    hand_model(cn_step=10.0).save(root / COSTS_NAME)
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=lambda s: None)
    assert set(_schemes(root, cfg).values()) == {"verlet"}


def test_unreadable_stored_model_is_refused(tmp_path, no_outputs):
    from granular_sound.study.tasks import reproduce

    root = tmp_path / "st"
    root.mkdir()
    (root / COSTS_NAME).write_text("{}")
    with pytest.raises(InputError, match=COSTS_NAME):
        reproduce(mini_config(), root, scheduler="synchronous", progress=False,
                  echo=lambda s: None)


def test_fixed_integrator_needs_no_model(tmp_path, monkeypatch, no_outputs):
    from granular_sound.study.tasks import reproduce

    monkeypatch.setattr(costs_mod, "measure_costs", lambda **k: pytest.fail("measured"))
    root = tmp_path / "st"
    reproduce(mini_config(integrator="verlet"), root, scheduler="synchronous",
              progress=False, echo=lambda s: None)
    assert not (root / COSTS_NAME).exists()
