"""The tiny preset end to end: tasks, resume, figures, summary, report, and the physics
that holds even at N = 1024."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from granular_sound.study.config import preset
from granular_sound.study.layout import run_path
from granular_sound.study.tasks import reproduce, task_list


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    cfg = preset("tiny")
    summary = reproduce(cfg, root, workers=2, progress=False, echo=lambda s: None)
    return cfg, root, summary


def _modes(summary, eps, pol):
    return sorted((m for m in summary["modes"] if m["eps"] == eps and m["pol"] == pol),
                  key=lambda m: m["k"])


def test_outputs_written(tiny):
    cfg, root, summary = tiny
    for i in range(1, 8):
        assert (root / "figures" / f"fig{i}.png").stat().st_size > 1000
        assert (root / "figures" / f"fig{i}.pdf").exists()
    on_disk = json.loads((root / "summary.json").read_text())
    for key in ("preset", "n", "samples", "eps", "v_l0", "v_t0", "ir", "modes"):
        assert key in on_disk
    assert on_disk["preset"] == "tiny" and on_disk["n"] == 1024 and on_disk["samples"] == 2
    assert len(on_disk["modes"]) == len(cfg.eps) * 2 * len(cfg.k_indices)
    report = (root / "report.md").read_text()
    assert "k_L^IR" in report and "Omega_T^IR < Omega_L^IR" in report


def test_attenuation_inset_label_sits_above_its_curves(tiny, tmp_path):
    """Figs. 6 and 7: the inset's label is inside the inset, above every point it shows
    (as a title above the inset it sat on the main panel's points)."""
    import matplotlib

    matplotlib.use("Agg")
    import xarray as xr

    from granular_sound.study import figures as F

    _, root, summary = tiny
    with xr.open_dataset(root / "analysis.nc") as ds, F.paper_style():
        for pol, v0 in (("L", summary["v_l0"]), ("T", summary["v_t0"])):
            fig = F.fig_speed_attenuation(ds, pol, v0, tmp_path / f"f{pol}")
            fig.canvas.draw()
            inset = fig.axes[1].child_axes[0]
            (label,) = inset.texts
            box = label.get_window_extent()
            frame = inset.get_window_extent()
            assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and box.y1 <= frame.y1
            points = np.concatenate([line.get_xydata() for line in inset.lines])
            y_top = inset.transData.transform(points)[:, 1].max()
            assert box.y0 > y_top, (pol, box.y0, y_top)


def test_claims_this_n_cannot_resolve_are_not_resolved(tiny):
    """The legend reserves "reproduced" / "not reproduced" for what the data decide: a row
    whose last column says this N or k range cannot resolve the claim is "not resolved"."""
    _, root, summary = tiny
    rows = summary["claims"]
    assert rows
    for c in rows:
        if not c["resolvable"].startswith("yes"):
            assert c["verdict"] == "not resolved", c
    report = (root / "report.md").read_text()
    table = report.split("## Verdicts")[1].split("\n\n")[1].splitlines()[2:]
    assert len(table) == len(rows)
    for line in table:
        cells = [x.strip() for x in line.strip("|").split("|")]
        assert len(cells) == 6, line
        if cells[5].startswith(("no", "partly", "k range", "needs")):
            assert cells[4] == "not resolved", line


def test_every_verdict_carries_value_error_and_tolerance(tiny):
    """summary.json: per claim the decisive value, its standard error over the two samples
    (or the fit's, named), the expectation and the tolerance; every check likewise."""
    _, root, _ = tiny
    claims = json.loads((root / "summary.json").read_text())["claims"]
    assert len(claims) == 14
    for c in claims:
        for key in ("value", "stderr", "stderr_method", "n_samples", "expected", "tolerance",
                    "criterion", "verdict", "checks"):
            assert key in c, (key, c["claim"])
        assert c["n_samples"] == 2
        for x in c["checks"]:
            errs = [x[e] for e in ("stderr_samples", "stderr_fit", "stderr_regression")
                    if x[e] is not None]
            if errs:
                assert x["stderr"] == max(errs)
            if x["verdict"] in ("reproduced", "not reproduced") and x["rule"] != "info":
                assert x["tolerance"] is not None
    assert any(x["stderr_samples"] is not None for c in claims for x in c["checks"])
    # two samples: the standard error of v(0) is |v_1 - v_2| / 2
    s = json.loads((root / "summary.json").read_text())
    v = [json.loads((root / "samples" / f"s{i}" / "moduli.json").read_text())["v_l"]
         for i in range(2)]
    assert s["v_l0_stderr"] == pytest.approx(abs(v[0] - v[1]) / 2, rel=1e-9)


def test_longitudinal_faster_than_transverse(tiny):
    _, _, s = tiny
    for eps in s["eps"]:
        assert _modes(s, eps, "L")[0]["v"] > 1.5 * _modes(s, eps, "T")[0]["v"]


def test_attenuation_grows_with_eps(tiny):
    _, _, s = tiny
    for pol in ("L", "T"):
        for j in range(2):  # the two lowest k, where every fit is below the IR limit
            g = [_modes(s, e, pol)[j]["gamma"] for e in s["eps"]]
            assert all(np.diff(g) > 0), (pol, j, g)


def test_ir_limit_falls_with_eps(tiny):
    _, _, s = tiny
    om = {(r["eps"], r["pol"]): r["omega_ir"] for r in s["ir"] if r["bracketed"]}
    t = [om[(e, "T")] for e in s["eps"] if (e, "T") in om]
    assert len(t) >= 2 and all(np.diff(t) < 0)
    # eps = 1: the L limit is bracketed and lies above the T limit
    assert om[(1.0, "L")] > om[(1.0, "T")]


def test_lowest_k_phase_speed_matches_moduli(tiny):
    _, _, s = tiny
    v_l, v_t = _modes(s, 0.0, "L")[0]["v"], _modes(s, 0.0, "T")[0]["v"]
    assert abs(v_l - s["v_l0"]) / s["v_l0"] < 0.10
    assert abs(v_t - s["v_t0"]) / s["v_t0"] < 0.10


def test_rerun_recomputes_nothing(tiny):
    cfg, root, _ = tiny
    outputs = [root / "samples" / "s0" / "packing.h5", run_path(root, 1, 0.2, 4)]
    before = [p.stat().st_mtime_ns for p in outputs]
    msgs = []
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=msgs.append)
    assert f"{len(task_list(cfg, root))} tasks, {len(task_list(cfg, root))} already done" \
        in msgs[0]
    assert [p.stat().st_mtime_ns for p in outputs] == before


def test_killed_study_resumes_only_missing_task(tiny):
    cfg, root, _ = tiny
    lost = run_path(root, 0, 1.0, 2)
    lost.unlink()  # as if the worker died before writing it
    kept = run_path(root, 0, 1.0, 4)
    t_kept = kept.stat().st_mtime_ns
    msgs = []
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=msgs.append)
    n = len(task_list(cfg, root))
    assert f"{n} tasks, {n - 1} already done" in msgs[0]
    assert lost.exists() and kept.stat().st_mtime_ns == t_kept


class _Crash(Exception):
    pass


def test_interrupted_block_resumes_from_its_checkpoint(tiny, monkeypatch):
    """A block interrupted after a checkpoint leaves a partial run file (complete = 0)
    beside the checkpoint: the study must not count it as done, and must finish it from
    the checkpoint with the records of an uninterrupted run, bit for bit."""
    from granular_sound.dynamics import simulation
    from granular_sound.dynamics.run_format import run_complete
    from granular_sound.dynamics.simulation import open_run
    from granular_sound.study.task_env import finished

    cfg, root, _ = tiny
    run = run_path(root, 1, 0.2, 2)
    full = open_run(run)
    run.unlink()
    real = simulation.simulate
    calls = []

    def crash(info):
        calls.append(info["step"])
        if len(calls) == 2:
            raise _Crash

    def interrupted(*args, **kw):
        return real(*args, **kw, observer=crash, checkpoint_interval=0.0, chunk_steps=40)

    monkeypatch.setattr(simulation, "simulate", interrupted)
    with pytest.raises(_Crash):
        reproduce(cfg, root, scheduler="synchronous", progress=False, echo=lambda s: None)
    monkeypatch.setattr(simulation, "simulate", real)
    ckpt = run.with_name(run.name + ".ckpt")
    assert run.exists() and ckpt.exists()
    assert not run_complete(run) and not finished(run) and open_run(run).attrs["complete"] == 0
    msgs = []
    reproduce(cfg, root, scheduler="synchronous", progress=False, echo=msgs.append)
    n = len(task_list(cfg, root))
    assert f"{n} tasks, {n - 1} already done" in msgs[0]
    assert run_complete(run) and finished(run) and not ckpt.exists()
    done = open_run(run)
    for name in ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
                 "potential_energy", "dissipated_energy"):
        np.testing.assert_array_equal(done[name].values, full[name].values)


def test_other_config_in_same_folder_refused(tiny):
    from granular_sound.errors import InputError

    cfg, root, _ = tiny
    other = preset("tiny")
    other.samples = 3
    with pytest.raises(InputError, match="samples"):
        reproduce(other, root, scheduler="synchronous", progress=False, echo=lambda s: None)


def test_block_times_rule():
    from granular_sound.study.tasks import block_times

    cfg = preset("paper").to_dict()
    k = 2 * math.pi / 1371.5
    t_max, sample_dt = block_times(cfg, 1, 1371.5, 0.8, 0.28)
    assert t_max == pytest.approx(cfg["periods"] * 2 * math.pi / (0.28 * k))
    assert sample_dt == 1.0  # capped at 1 t0 so spectra reach omega = pi
    t_cap, _ = block_times(cfg, 1, 1371.5, 0.8, 0.1)
    assert t_cap == cfg["t_cap"]
    t_lo, dt_hi = block_times(cfg, 600, 1371.5, 0.8, 2.8)
    assert t_lo == cfg["t_min"] and dt_hi == pytest.approx(2 * math.pi / (0.8 * 600 * k) / 40)


def test_local_cluster_tolerates_starved_processes(tmp_path):
    """The study's local cluster runs with long comm timeouts and worker TTL
    (``tasks.LOCAL_CLUSTER_CONFIG``), in its workers too: a study run at low priority on a
    loaded machine must not lose its scheduler after Dask's default 30 s. Outside the run
    the caller's Dask settings are back."""
    import dask
    import distributed  # noqa: F401 - loads Dask's distributed settings

    from granular_sound.study.tasks import LOCAL_CLUSTER_CONFIG, _run_dask

    def settings(threads=None):
        import dask

        return {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG}

    before = settings()
    out = _run_dask([("settings", settings, (), ())], [], None, 1, False, tmp_path)
    assert out["settings"] == LOCAL_CLUSTER_CONFIG
    assert dask.utils.parse_timedelta(out["settings"]["distributed.comm.timeouts.tcp"]) >= 300
    assert settings() == before != LOCAL_CLUSTER_CONFIG


def test_local_cluster_keeps_the_distributed_settings_of_a_fresh_process(tmp_path):
    """In a process that had not imported distributed before the study's cluster (a study
    with a fixed integrator measures no cost model first), Dask's distributed settings are
    all still there after the run, and the analysis's netCDF writer works: the settings of
    the run's ``dask.config.set`` must not take distributed's defaults with them."""
    import subprocess
    import sys

    code = f"""
import sys
assert "distributed" not in sys.modules
from pathlib import Path
import dask, numpy as np, xarray as xr
from granular_sound.study.tasks import _run_dask
out = _run_dask([("one", lambda threads=None: 1, (), ())], [], None, 1, False,
                Path({str(tmp_path)!r}))
assert out == {{"one": 1}}
print(dask.utils.parse_timedelta(dask.config.get("distributed.comm.timeouts.connect")) > 0)
xr.Dataset({{"x": ("t", np.arange(3.0))}}).to_netcdf({str(tmp_path / "a.nc")!r}, engine="h5netcdf")
print("written")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["True", "written"]  # distributed's own setting is back
    with __import__("xarray").open_dataset(tmp_path / "a.nc") as ds:
        assert ds["x"].values.tolist() == [0.0, 1.0, 2.0]


def _worker(*_, threads=None):
    """(memory limit, resources) of the Dask worker running the task."""
    import distributed

    w = distributed.get_worker()
    return w.memory_manager.memory_limit, dict(w.state.total_resources)


def test_local_cluster_workers_get_the_memory_they_were_sized_for(tmp_path):
    """Each worker of the study's local cluster may hold its budget of the cluster plan
    (``costs.cluster_plan``) before Dask's nanny stops it, not Dask's own share, so a task
    the study has sized its cluster for is not killed."""
    from granular_sound.study.costs import ClusterPlan
    from granular_sound.study.tasks import _run_dask

    out = _run_dask([("w", _worker, (), ())], [], None, 1, False, tmp_path,
                    plan=ClusterPlan(1, (3 * 2**30,), 1, ""))
    assert out["w"] == (3 * 2**30, {})


def test_a_mixed_cluster_runs_the_factorising_tasks_on_their_workers(tmp_path):
    """With workers of two budgets, each task is submitted once its dependencies are done
    and asks for what ``place`` says: the tasks asking for FACTORISE run on the larger
    worker (the only one that has it), the others anywhere, in dependency order."""
    from granular_sound.study.costs import ClusterPlan
    from granular_sound.study.tasks import FACTORISE, _run_dask

    def after(x, threads=None):
        return ("after", x)

    tasks = [("a", _worker, (), ()), ("f1", _worker, ("a",), ("a",)), ("b", after, ("a",), ("a",)),
             ("f2", _worker, (), ()), ("c", _worker, (), ())]
    asked = []

    def place(task, results):
        asked.append((task[0], sorted(results)))
        return {FACTORISE: 1} if task[0].startswith("f") else None

    plan = ClusterPlan(2, (3 * 2**30, 2**30), 1, "")
    out = _run_dask(tasks, [], None, None, False, tmp_path, plan=plan, place=place)
    assert out["f1"] == out["f2"] == (3 * 2**30, {FACTORISE: 1})
    assert out["b"] == ("after", out["a"])  # the dependency's result, not its future
    assert {k for k, _ in asked} == {t[0] for t in tasks}
    assert dict(asked)["f1"] == dict(asked)["b"] == ["a"]  # placed once "a" was done
    assert all(v[0] in (3 * 2**30, 2**30) for k, v in out.items() if k != "b")


def test_placement_asks_for_a_factorisation_only_for_a_crank_nicolson_block(tmp_path,
                                                                          monkeypatch):
    """The placement decides as the block itself will (``block_plan`` with its packing's
    box), and a block already done, or a task that is not a block, asks for nothing."""
    from test_costs import hand_model

    from granular_sound.io.formats import load_configuration
    from granular_sound.study import tasks as tasks_mod
    from granular_sound.study.tasks import FACTORISE, _placement, block_plan

    cfg = preset("tiny").to_dict() | {"integrator": "auto"}
    pack = str(Path(__file__).parent / "data" / "ref1024" / "packing.xyz")
    mods = [{"v_l": 0.78, "v_t": 0.3}, {"v_l": 0.76, "v_t": 0.31}]
    results = {"pack-0": pack, "moduli-0": mods[0], "moduli-1": mods[1]}
    lx = load_configuration(pack).box.lx
    implicit, explicit = hand_model(cn_step=1e-9, cn_factor=0.0), hand_model(cn_step=1.0)

    def block(model):
        args = ("pack-0", ["moduli-0", "moduli-1"], 0.2, 1, cfg, model, str(tmp_path / "r.nc"))
        return ("sim-0-0.2-1", tasks_mod.task_simulate, args, ("pack-0", "moduli-0", "moduli-1"))

    assert block_plan(cfg, mods, 0.2, 1, lx, implicit)[3] == "crank-nicolson"
    assert block_plan(cfg, mods, 0.2, 1, lx, explicit)[3] == "verlet"
    assert _placement(implicit)(block(implicit), results) == {FACTORISE: 1}
    assert _placement(explicit)(block(explicit), results) is None
    pack_task = ("pack-0", tasks_mod.task_pack, (cfg, 0, pack), ())
    assert _placement(implicit)(pack_task, results) is None
    monkeypatch.setattr(tasks_mod, "_finished", lambda out: True)  # the block is done
    assert _placement(implicit)(block(implicit), results) is None
