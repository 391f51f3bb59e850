"""The command line's reliability policy, one test per defect of the QA report.

Write policy (an output that is an input is refused, an existing one needs --overwrite, the
extension must match the format, the folder must accept a file before any work, the
umask is kept); checks that NaN cannot pass; sizes checked against memory; distributed
runs that find their files; runs that say what they did; messages that name the real
problem. Every failure is one line "error: ..." with exit status 2.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from granular_sound.cli.main import main
from granular_sound.errors import InputError

LINUX = sys.platform.startswith("linux")


def cli(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> bool:
    lines = err.strip().splitlines()
    return bool(lines) and lines[-1].startswith("error: ") and "Traceback" not in err


@pytest.fixture(scope="module")
def packing_file(tmp_path_factory):
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.packing import make_packing

    path = tmp_path_factory.mktemp("policy") / "p.h5"
    save_packing(path, make_packing(64, seed=3))
    return path


@pytest.fixture(scope="module")
def run_file(packing_file):
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.io.loading import load_packing

    p, st = load_packing(packing_file)
    out = packing_file.parent / "run.nc"
    simulate(p, st, 0.2, [(1, "L", "x"), (1, "T", "y")], t_max=20.0, out=out, progress=False,
             packing_path=str(packing_file))
    return out


# ----------------------------------------------------------------------- data loss
def test_analyze_refuses_its_input_as_output(run_file, tmp_path, capsys):
    before = run_file.read_bytes()
    for extra in ([], ["--overwrite"]):
        code, _, err = cli(["analyze", run_file, "--out", run_file, *extra], capsys)
        assert code == 2 and "is the input" in err and one_error_line(err), err
    link = tmp_path / "another-name.nc"  # the same file (inode) under another name
    os.link(run_file, link)
    code, _, err = cli(["analyze", run_file, "--out", link, "--overwrite"], capsys)
    assert code == 2 and "is the input" in err
    assert run_file.read_bytes() == before


def test_export_refuses_its_input_and_a_wrong_extension(packing_file, tmp_path, capsys):
    before = packing_file.read_bytes()
    for extra in ([], ["--overwrite"]):
        code, _, err = cli(["export", packing_file, "--format", "gsd", "--out", packing_file,
                            *extra], capsys)
        assert code == 2 and "is the input" in err and one_error_line(err)
    assert packing_file.read_bytes() == before
    code, _, err = cli(["export", packing_file, "--format", "xyz", "--out", tmp_path / "q.h5"],
                       capsys)
    assert code == 2 and ".xyz or .extxyz" in err and not (tmp_path / "q.h5").exists()
    code, _, err = cli(["export", packing_file, "--format", "gsd", "--out", tmp_path / "q.xyz"],
                       capsys)
    assert code == 2 and ".gsd" in err
    assert cli(["export", packing_file, "--format", "gsd", "--out", tmp_path / "q.gsd"],
               capsys)[0] == 0


def test_simulate_refuses_its_packing_as_output(packing_file, tmp_path, capsys):
    before = packing_file.read_bytes()
    alias = tmp_path / "alias.nc"  # a name that looks like a run file, but is the packing
    alias.symlink_to(packing_file)
    for out in (packing_file, alias):
        code, _, err = cli(["simulate", packing_file, "--out", out, "--overwrite", "--eps", "0.1",
                            "--k-index", "1", "--t-max", "5", "--no-progress"], capsys)
        assert code == 2 and "is the input" in err and one_error_line(err), err
    assert packing_file.read_bytes() == before


def _command(name, packing_file, run_file, out):
    return {
        "pack": ["pack", "--n", "32", "--seed", "1", "--out", out, "--quiet"],
        "export": ["export", packing_file, "--format", "xyz", "--out", out],
        "matrices": ["matrices", packing_file, "--out", out],
        "dos": ["dos", packing_file, "--out", out, "--method", "exact"],
        "crystal": ["crystal", "--nx", "6", "--ny", "4", "--out", out],
        "analyze": ["analyze", run_file, "--out", out],
        "simulate": ["simulate", packing_file, "--out", out, "--eps", "0.1", "--k-index", "1",
                     "--pol", "L", "--t-max", "5", "--no-progress"],
    }[name]


OUT_NAMES = {"pack": "x.h5", "export": "x.xyz", "matrices": "x.npz", "dos": "x.csv",
             "crystal": "x.xyz", "analyze": "x.nc", "simulate": "x.nc"}


@pytest.mark.parametrize("name", sorted(OUT_NAMES))
def test_existing_output_refused_unless_overwrite(name, packing_file, run_file, tmp_path,
                                                  capsys):
    out = tmp_path / OUT_NAMES[name]
    out.write_bytes(b"precious")
    code, _, err = cli(_command(name, packing_file, run_file, out), capsys)
    assert code == 2 and "exists" in err and "--overwrite" in err and one_error_line(err), err
    assert out.read_bytes() == b"precious"
    code, _, err = cli([*_command(name, packing_file, run_file, out), "--overwrite"], capsys)
    assert code == 0, err
    assert out.read_bytes() != b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no temporary left


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o077, 0o600)])
def test_outputs_keep_the_umask(umask, mode, tmp_path, capsys):
    from granular_sound.io.atomic import atomic_path

    old = os.umask(umask)
    try:
        assert cli(["crystal", "--nx", "6", "--ny", "4", "--out", tmp_path / "c.h5"],
                   capsys)[0] == 0
        with atomic_path(tmp_path / "t.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    for name in ("c.h5", "t.txt"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_relative_study_folder_is_made_absolute(tmp_path, monkeypatch):
    import granular_sound.study.tasks as tasks

    class Stop(Exception):
        pass

    seen = {}

    def capture(task_list, todo, progress):
        seen["outputs"] = [tasks._output_of(t) for t in task_list]
        raise Stop

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tasks, "_run_synchronous", capture)
    with pytest.raises(Stop):
        tasks.reproduce(mini_config(), "st", scheduler="synchronous", progress=False,
                        echo=lambda s: None)
    assert seen["outputs"] and all(os.path.isabs(p) for p in seen["outputs"])
    assert all(p.startswith(str(tmp_path / "st")) for p in seen["outputs"])


# ---------------------------------------------------------------- silently wrong
def _with_coincident(packing_file, path, shift):
    from granular_sound.io.formats import load_configuration, write_xyz
    from granular_sound.jamming.packing import Packing

    p = load_configuration(packing_file)
    pos = p.positions.copy()
    pos[5] = pos[17] + shift
    write_xyz(path, Packing(pos, p.diameters, p.box))
    return path


@pytest.mark.parametrize("shift", [0.0, 3e-8])
def test_coincident_disks_refused_by_name(packing_file, tmp_path, capsys, shift):
    from granular_sound.io.formats import load_configuration

    src = _with_coincident(packing_file, tmp_path / "c.xyz", np.array([shift, 0.0]))
    with pytest.raises(InputError, match=r"disks 5 and 17 are at distance [0-9.e-]+ \(< 1e-06"):
        load_configuration(src)
    for args in (["info", src], ["matrices", src, "--out", tmp_path / "m.npz"],
                 ["simulate", src, "--out", tmp_path / "r.nc", "--eps", "0.1", "--k-index",
                  "1", "--t-max", "5", "--no-progress"]):
        code, out, err = cli(args, capsys)
        assert code == 2 and "disks 5 and 17" in err and one_error_line(err), (args, err)
        assert "nan" not in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.xyz"]


def test_nan_force_fails_the_balance_check(packing_file, monkeypatch):
    import dataclasses

    import granular_sound.io.loading as loading
    from granular_sound.jamming.packing import analyse

    def nan_state(packing):
        return dataclasses.replace(analyse(packing), max_force=float("nan"))

    assert not nan_state(loading.load_configuration(packing_file)).jammed(1e-9)
    monkeypatch.setattr(loading, "analyse", nan_state)
    for relax in (False, True):
        with pytest.raises(InputError, match="max \\|F\\|/m = nan"):
            loading.load_packing(packing_file, allow_relax=relax)


@pytest.mark.parametrize("change", [["--k-index", "1,1"], ["--dir", "x,x"], ["--pol", "L,L"],
                                    ["--k-index", "1,01"]])
def test_duplicate_modes_refused(packing_file, tmp_path, capsys, change):
    opts = {"--k-index": "1", "--dir": "x", "--pol": "L", **dict([change])}
    out = tmp_path / "r.nc"
    code, _, err = cli(["simulate", packing_file, "--out", out, "--eps", "0.1", "--t-max", "5",
                        "--no-progress", *sum(map(list, opts.items()), [])], capsys)
    assert code == 2 and "given twice" in err and change[0] in err and one_error_line(err)
    assert not out.exists()


def test_duplicate_modes_refused_by_the_library(packing_file):
    from granular_sound.dynamics.simulation import simulate
    from granular_sound.io.loading import load_packing

    p, st = load_packing(packing_file)
    with pytest.raises(InputError, match="given twice"):
        simulate(p, st, 0.1, [(1, "L", "x"), (1, "L", "x")], t_max=5.0, progress=False)


def test_t_max_is_honoured_exactly(packing_file, tmp_path, capsys):
    from granular_sound.dynamics.simulation import open_run

    out = tmp_path / "r.nc"
    base = ["simulate", packing_file, "--eps", "0.1", "--k-index", "1", "--pol", "T",
            "--no-progress"]
    code, _, err = cli([*base, "--t-max", "5", "--out", out], capsys)
    assert code == 0, err
    ds = open_run(out)
    assert ds.time.values[-1] == pytest.approx(5.0, abs=1e-12)
    assert ds.attrs["t_max"] == pytest.approx(5.0, abs=1e-12)
    assert "fitted to t_max" in err and ds.attrs["dt_rule"].startswith("accuracy")
    omega_c = ds.attrs["carried_frequency"]
    assert ds.attrs["dt"] <= min(2 * math.pi / (120 * omega_c), 0.4 * ds.attrs["dt_limit"])
    assert ds.attrs["frequency_error_raw"] == pytest.approx((omega_c * ds.attrs["dt"]) ** 2 / 24)
    # a given step that does not divide t_max: refused with the nearest accepted values
    out2 = tmp_path / "r2.nc"
    code, _, err = cli([*base, "--t-max", "5", "--dt", "0.08", "--out", out2], capsys)
    assert code == 2 and one_error_line(err) and not out2.exists()
    assert "not a whole number of record intervals" in err
    accepted = re.findall(r"([0-9.]+) \(\d+ intervals\)", err)
    assert len(accepted) == 2 and float(accepted[0]) < 5 < float(accepted[1])
    code, _, err = cli([*base, "--t-max", accepted[1], "--dt", "0.08", "--out", out2], capsys)
    assert code == 0, err
    assert open_run(out2).time.values[-1] == pytest.approx(float(accepted[1]), rel=1e-12)


def test_samples_with_their_own_default_steps_analyse_together(tmp_path, capsys):
    from granular_sound.io.formats import save_packing
    from granular_sound.jamming.packing import make_packing

    runs = []
    for seed in (5, 6):
        p = tmp_path / f"p{seed}.h5"
        save_packing(p, make_packing(64, seed=seed))
        runs.append(tmp_path / f"r{seed}.nc")
        assert cli(["simulate", p, "--eps", "0.2", "--k-index", "1", "--t-max", "30",
                    "--out", runs[-1], "--no-progress"], capsys)[0] == 0
    code, out, err = cli(["analyze", *runs, "--json"], capsys)
    assert code == 0, err
    assert '"n_samples": 2' in out


# ------------------------------------------------------- tracebacks instead of messages
UNWRITABLE = ["/proc/granular-sound-test/x", "/sys/x"]


def _forbid(monkeypatch, *targets):
    def refuse(*_a, **_k):
        raise AssertionError("work started before the output was checked")

    for module, name in targets:
        monkeypatch.setattr(module, name, refuse)


@pytest.mark.skipif(not LINUX, reason="needs /proc and /sys")
@pytest.mark.parametrize("folder", UNWRITABLE)
@pytest.mark.parametrize("name", ["pack", "simulate", "analyze", "matrices", "dos", "export",
                                  "crystal"])
def test_unwritable_output_refused_before_any_work(name, folder, packing_file, run_file,
                                                   capsys, monkeypatch):
    import granular_sound.analysis.dataset as dataset
    import granular_sound.io.formats as formats
    import granular_sound.io.loading as loading
    import granular_sound.jamming.crystal as crystal
    import granular_sound.jamming.packing as packing

    _forbid(monkeypatch, (packing, "make_packing"), (loading, "load_packing"),
            (dataset, "analyze_runs"), (formats, "load_configuration"),
            (crystal, "triangular_crystal"))
    out = Path(folder + Path(OUT_NAMES.get(name, "x.h5")).suffix)
    code, _, err = cli(_command(name, packing_file, run_file, out), capsys)
    assert code == 2 and one_error_line(err) and "--out" in err, err
    assert "does not exist" in err or "cannot create a file" in err


@pytest.mark.skipif(not LINUX, reason="needs /proc")
def test_unwritable_figure_refused_before_the_csv(packing_file, tmp_path, capsys):
    out = tmp_path / "d.csv"
    code, _, err = cli(["dos", packing_file, "--out", out, "--figure", "/proc/d.png"], capsys)
    assert code == 2 and "--figure" in err and one_error_line(err)
    assert not out.exists()


def test_sizes_beyond_memory_refused(packing_file, tmp_path, capsys, monkeypatch):
    code, _, err = cli(["pack", "--n", "1000000000000", "--out", tmp_path / "x.h5"], capsys)
    assert code == 2 and "needs about" in err and "PB" in err and one_error_line(err)
    code, _, err = cli(["simulate", packing_file, "--eps", "0.1", "--k-index", "1",
                        "--t-max", "1e12", "--out", tmp_path / "r.nc", "--no-progress"], capsys)
    assert code == 2 and "needs about" in err and one_error_line(err)
    toml = tmp_path / "huge.toml"
    toml.write_text("n = 1000000000000\nk_indices = [1]\n")
    code, _, err = cli(["reproduce", "--config", toml, "--out", tmp_path / "st"], capsys)
    assert code == 2 and "needs about" in err and one_error_line(err)
    # a share of a machine, as a cluster's scheduler would grant it
    monkeypatch.setenv("GRANULAR_SOUND_MEMORY", "10M")
    code, _, err = cli(["pack", "--n", "20000", "--out", tmp_path / "x.h5"], capsys)
    assert code == 2 and "GRANULAR_SOUND_MEMORY is 10 MB" in err
    monkeypatch.setenv("GRANULAR_SOUND_MEMORY", "lots")
    code, _, err = cli(["pack", "--n", "20", "--out", tmp_path / "x.h5"], capsys)
    assert code == 2 and "GRANULAR_SOUND_MEMORY = 'lots'" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["huge.toml"]


def test_dense_dos_checked_against_memory(packing_file, tmp_path, capsys, monkeypatch):
    import granular_sound.resources as resources

    monkeypatch.setattr(resources, "physical_memory", lambda: 200_000)
    code, _, err = cli(["dos", packing_file, "--out", tmp_path / "d.csv", "--method", "exact"],
                       capsys)
    assert code == 2 and "density of states" in err and "needs about" in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_reproduce_refuses_a_config_folder_and_bad_schedulers(tmp_path, capsys):
    out = tmp_path / "st"
    code, _, err = cli(["reproduce", "--config", tmp_path, "--out", out], capsys)
    assert code == 2 and "--config" in err and "is a folder" in err and one_error_line(err)
    code, _, err = cli(["reproduce", "--preset", "tiny", "--scheduler", "foo://bar", "--out",
                        out], capsys)
    assert code == 2 and "unknown address scheme 'foo'" in err and one_error_line(err)
    t0 = time.monotonic()
    code, _, err = cli(["reproduce", "--preset", "tiny", "--scheduler",
                        f"tcp://127.0.0.1:{_free_port()}", "--scheduler-timeout", "1", "--out",
                        out], capsys)
    assert code == 2 and "no answer within 1 s" in err and one_error_line(err), err
    assert time.monotonic() - t0 < 15
    assert not out.exists()  # refused before the study folder was made


def mini_config(**kw):
    """A study of a few seconds: N = 64, one sample, two eps, two wave indices, no Fig. 1."""
    from granular_sound.study.config import StudyConfig

    base = dict(n=64, samples=1, eps=[0.0, 0.5], k_indices=[1, 2], t_min=40.0, t_cap=40.0,
                periods=1.0, samples_per_period=8, fig1=False)
    return StudyConfig(**{**base, **kw}).validate()


def test_workers_that_cannot_see_the_study_folder(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    import granular_sound.study.tasks as tasks

    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None,
                                  silence_logs=40) as cluster:
        with distributed.Client(cluster) as client:  # the real probe passes
            tasks._probe_workers(client, tmp_path, cluster.scheduler_address, 5.0)
        assert sorted(p.name for p in tmp_path.iterdir()) == []

        real = tasks.probe_folder

        def elsewhere(folder, name, token):  # as on a machine without this file system
            return real("/nonexistent" + folder, name, token)

        monkeypatch.setattr(tasks, "probe_folder", elsewhere)
        with pytest.raises(InputError, match="cannot use the study folder .*cannot be read"):
            tasks.reproduce(mini_config(), tmp_path / "st", scheduler=cluster.scheduler_address,
                            progress=False, echo=lambda s: None)
    assert not (tmp_path / "st" / "samples").exists()  # no task ran


# ------------------------------------------------------ interrupted, killed, resumed
def _run_vars(path):
    import xarray as xr

    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return {k: ds[k].values.copy() for k in ("u_l_real", "u_l_imag", "u_t_real",
                                                 "u_t_imag", "kinetic_energy")}


def _study_files(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.suffix == ".nc" and rel.startswith("runs"):
            out[rel] = _run_vars(p)
        elif p.suffix == ".h5":
            import h5py

            with h5py.File(p, "r") as f:
                out[rel] = np.array(f["positions"])
        elif p.suffix == ".json" and rel.startswith("samples"):
            import json

            moduli = json.loads(p.read_text())
            moduli.pop("solve_time")  # a wall time
            out[rel] = json.dumps(moduli, sort_keys=True)
    return out


def test_ctrl_c_of_reproduce_is_quiet_and_resumes_bitwise(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) at a random point
    of a study on a local cluster: no worker traceback, one line saying how to resume, and
    the resumed study's files bitwise those of an uninterrupted one."""
    from granular_sound.study.tasks import run_tasks

    cfg = mini_config(t_min=800.0, t_cap=800.0)  # tasks of a fraction of a second each
    ref = tmp_path / "ref"
    ref.mkdir()
    run_tasks(cfg, ref, scheduler="synchronous", progress=False, echo=lambda s: None)
    toml = tmp_path / "mini.toml"
    toml.write_text(cfg.to_toml())
    out = tmp_path / "st"
    proc = subprocess.Popen([sys.executable, "-m", "granular_sound.cli", "reproduce",
                             "--config", str(toml), "--out", str(out), "--workers", "1",
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, env=dict(os.environ, NUMBA_NUM_THREADS="1"))
    first = out / "samples" / "s0" / "packing.h5"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(float(np.random.default_rng().uniform(0.0, 1.0)))
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    if proc.returncode != 0:  # (it may have finished first on a fast machine)
        assert proc.returncode == 130, err
        assert "rerun the same command to resume" in err.strip().splitlines()[-1], err
    msgs = []
    run_tasks(cfg, out, scheduler="synchronous", progress=False, echo=msgs.append)
    expect, got = _study_files(ref), _study_files(out)
    assert sorted(expect) == sorted(got) and len(expect) == 2 + 4  # packing, moduli, 4 runs
    for key, value in expect.items():
        if isinstance(value, dict):
            for name in value:
                np.testing.assert_array_equal(got[key][name], value[name], err_msg=key)
        else:
            np.testing.assert_array_equal(got[key], value, err_msg=key)


def test_interrupted_study_says_how_to_resume(tmp_path, capsys, monkeypatch):
    import granular_sound.study.tasks as tasks

    toml = tmp_path / "mini.toml"
    toml.write_text(mini_config().to_toml())
    real = tasks.task_simulate
    calls = []

    def interrupted(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(tasks, "task_simulate", interrupted)
    args = ["reproduce", "--config", toml, "--out", tmp_path / "st", "--scheduler",
            "synchronous", "--no-progress"]
    code, _, err = cli(args, capsys)
    assert code == 130 and "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"interrupted: the finished tasks are kept in "
                                            f"{tmp_path / 'st'}; rerun the same command to "
                                            "resume")


def test_killed_pack_leaves_the_old_file_or_a_whole_new_one(tmp_path):
    """SIGKILL of pack at a random point: the output is the old file or a complete packing
    (atomic writes), never half of either."""
    from granular_sound.io.formats import load_configuration

    out = tmp_path / "p.h5"
    out.write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-m", "granular_sound.cli", "pack", "--n", "256",
                             "--out", str(out), "--overwrite", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(float(np.random.default_rng().uniform(0.5, 3.0)))
    proc.kill()
    proc.wait()
    if out.read_bytes() != b"old":
        assert load_configuration(out).n == 256


def test_simulate_reads_its_packing_file_once(packing_file, tmp_path, capsys, monkeypatch):
    import granular_sound.io.loading as loading

    reads = []
    real = loading.load_configuration

    def counting(path):
        reads.append(str(path))
        return real(path)

    import granular_sound.io.formats as formats

    # the command's own import (from io.formats) and load_packing's (io.loading)
    monkeypatch.setattr(formats, "load_configuration", counting)
    monkeypatch.setattr(loading, "load_configuration", counting)
    code, _, err = cli(["simulate", packing_file, "--eps", "0.1", "--k-index", "1", "--pol",
                        "T", "--t-max", "5", "--out", tmp_path / "r.nc", "--no-progress"],
                       capsys)
    assert code == 0, err
    assert reads == [str(packing_file)]
