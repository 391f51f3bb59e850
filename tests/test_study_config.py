import pytest

from granular_sound.cli.main import main
from granular_sound.errors import InputError
from granular_sound.study.config import PRESETS, StudyConfig, preset


@pytest.mark.parametrize("name", list(PRESETS))
def test_preset_toml_round_trip(name, tmp_path):
    cfg = preset(name)
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    back = StudyConfig.from_toml(path)
    assert back == cfg


def test_presets_have_the_documented_sizes():
    assert preset("paper").n == 2**21 and preset("medium").n == 2**18
    assert preset("paper").k_indices[0] == 1  # k_min = 2 pi / L
    assert min(preset("paper").eps) == 0.0 and max(preset("paper").eps) == 1.0
    # every preset includes the wave index nearest the paper's k ~ 2.93 (Fig. 2)
    from granular_sound.jamming.packing import bidisperse_diameters, box_for

    for cfg in PRESETS.values():
        lx = box_for(bidisperse_diameters(cfg.n, 1.4, 0.5), 0.9).lx
        assert round(2.93 * lx / (2 * 3.141592653589793)) in cfg.k_indices


def test_dump_config_then_edit_and_pass_back(tmp_path, capsys):
    assert main(["reproduce", "--preset", "tiny", "--dump-config"]) == 0
    text = capsys.readouterr().out
    edited = text.replace("samples = 2", "samples = 3")
    (tmp_path / "s.toml").write_text(edited)
    cfg = StudyConfig.from_toml(tmp_path / "s.toml")
    assert cfg.samples == 3 and cfg.n == 1024


@pytest.mark.parametrize(
    "line, match",
    [
        ('n = "many"', "n = 'many'"),
        ("n = 4", "n = 4"),
        ("eps = [0.0, -0.1]", "eps"),
        ("k_indices = [0, 1]", "k_indices"),
        ("k_indices = [1, 100000]", "Nyquist"),
        ('pols = ["L", "X"]', "pols"),
        ('dirs = ["z"]', "dirs"),
        ("samples = 0", "samples"),
        ("phi = 1.5", "phi"),
        ('model = "lorentz"', "model"),
        ('backend = "cuda"', "backend"),
        ("bogus = 1", "unknown study parameter"),
        ("n = [1", "not valid TOML"),
    ],
)
def test_bad_config_rejected(line, match, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(line + "\n")
    with pytest.raises(InputError, match=match):
        StudyConfig.from_toml(path)
    code = main(["reproduce", "--config", str(path), "--out", str(tmp_path / "st")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert not (tmp_path / "st").exists()  # rejected before any work


def test_unknown_preset(capsys):
    assert main(["reproduce", "--preset", "huge"]) == 2
    assert "tiny, small, medium, paper" in capsys.readouterr().err


def test_auto_integrator_takes_the_implicit_step_only_where_it_pays():
    from granular_sound.study.config import block_times, box_length
    from granular_sound.study.tasks import block_steps

    def choices(name, eps=1.0):
        cfg = preset(name)
        lx = box_length(cfg.n, cfg.phi)
        out = []
        for k in cfg.k_indices:
            t_max, sample_dt = block_times(cfg.to_dict(), k, lx, 1.0, 0.3)
            period_l = lx / k  # v_L = 1
            out.append(block_steps(cfg.to_dict(), eps, t_max, sample_dt, period_l)[2])
        return out

    assert set(choices("small", 0.2)) == {"verlet"}  # N = 8192: explicit steps are cheap
    paper = choices("paper")
    assert paper[0] == "crank-nicolson" and paper[-1] == "verlet"  # k_min vs k ~ 3
    # by the fixed model, at eps = 0.2 Verlet's step of 0.8 dt_lim is cheaper everywhere
    assert set(choices("paper", 0.2)) == {"verlet"}
    cfg = preset("paper").to_dict() | {"integrator": "verlet"}
    assert block_steps(cfg, 0.2, 40000.0, 1.0, 1400.0)[2] == "verlet"
    cfg = preset("tiny").to_dict() | {"integrator": "crank-nicolson"}
    dt, every, scheme = block_steps(cfg, 0.2, 600.0, 0.5, 100.0)
    assert (dt, every, scheme) == (3.33, 1, "crank-nicolson")  # 30 steps per L period
    # Verlet at the same block: 120 steps per L period (0.833), under 0.8 dt_lim (0.329,
    # simulation.stability_fraction up to eps = 0.5); 0.4 dt_lim at eps = 1
    cfg["integrator"] = "verlet"
    dt, every, scheme = block_steps(cfg, 0.2, 600.0, 0.5, 100.0)
    assert (dt, every, scheme) == (0.329, 2, "verlet")
    assert block_steps(cfg, 0.5, 600.0, 0.5, 100.0)[0] == 0.179
    assert block_steps(cfg, 0.0, 600.0, 0.5, 100.0)[0] == 0.565  # 0.8 * 2 / sqrt(8)
    assert block_steps(cfg, 1.0, 600.0, 0.5, 100.0)[0] == 0.0485
    assert block_steps(cfg | {"nonlinear": True}, 0.2, 600.0, 0.5, 100.0)[0] == 0.329
    dt, every, scheme = block_steps(cfg, 0.2, 600.0, 0.5, 10.0)  # 12 steps per t0: accuracy
    assert (dt, every, scheme) == (0.0833, 6, "verlet")


def test_minimizer_field(tmp_path, capsys, monkeypatch):
    """The packings' minimiser: auto by default (FIRE below 2^17 disks, FIRE with domains
    from there on), the names ``pack --minimizer`` accepts, a bad one refused in one line
    naming it and the accepted names, recorded in the TOML and passed to make_packing by
    the pack task."""
    from granular_sound.jamming.minimizers import MINIMIZERS
    from granular_sound.study import config, tasks

    assert config.MINIMIZERS == MINIMIZERS
    assert StudyConfig().minimizer == "auto"
    assert all(cfg.minimizer == "auto" for cfg in PRESETS.values())
    cfg = StudyConfig.from_dict({"minimizer": "newton"})
    assert cfg.minimizer == "newton" and 'minimizer = "newton"' in cfg.to_toml()
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert StudyConfig.from_toml(path) == cfg
    for line, match in [('minimizer = "lbfgs"', "minimizer = 'lbfgs': accepted are auto, "
                         "fire, domain-fire, newton"),
                        ("minimizer = 1", "minimizer = 1: must be of type str"),
                        ('minimizer = "newton"\nbackend = "jax"', "numba backend only"),
                        ('minimizer = "domain-fire"\nbackend = "jax"', "numba backend only"),
                        ('n = 262144\nminimizer = "domain-fire"\nbackend = "jax"',
                         "runs domain-fire")]:
        path.write_text(line + "\n")
        with pytest.raises(InputError, match=match):
            StudyConfig.from_toml(path)
        code = main(["reproduce", "--config", str(path), "--out", str(tmp_path / "st")])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and "minimizer" in err
        assert not (tmp_path / "st").exists()

    seen = {}

    def fake_make_packing(*args, **kwargs):
        seen.update(kwargs)
        raise RuntimeError("stop")

    monkeypatch.setattr("granular_sound.jamming.packing.make_packing", fake_make_packing)
    for name in MINIMIZERS:
        c = StudyConfig(n=64, k_indices=[1], minimizer=name).validate(memory=False).to_dict()
        with pytest.raises(RuntimeError, match="stop"):
            tasks.task_pack(c, 0, str(tmp_path / "p.h5"))
        assert seen["minimizer"] == name


def test_nonlinear_field_and_block(tmp_path, packing256):
    """``nonlinear = true``: refused with the integrator, backend or fixed positions it cannot
    run, recorded in the TOML; a block of the study is then the nonlinear run itself (velocity
    Verlet even where "auto" would take Crank-Nicolson), the same records as
    ``simulate_nonlinear`` called directly."""
    import numpy as np
    import xarray as xr

    from granular_sound.dynamics.nonlinear import simulate_nonlinear
    from granular_sound.dynamics.waves import Mode
    from granular_sound.io.formats import save_packing
    from granular_sound.study import tasks

    assert StudyConfig().nonlinear is False
    cfg = StudyConfig.from_dict({"nonlinear": True, "skin": 0.2})
    assert "nonlinear = true" in cfg.to_toml()
    for bad, match in [({"integrator": "crank-nicolson"}, "Verlet only"),
                       ({"backend": "jax"}, "numba backend only"),
                       ({"fixed_positions": True}, "moving positions"),
                       ({"skin": 0.0}, r"skin = 0.0: must be a number in \(0, 1\]")]:
        with pytest.raises(InputError, match=match):
            StudyConfig.from_dict({"nonlinear": True, **bad}).validate(memory=False)
    p, st = packing256
    src = tmp_path / "p.h5"
    save_packing(src, p, st)
    c = StudyConfig(n=256, k_indices=[1], eps=[1.0], pols=["T"], dirs=["x"], nonlinear=True,
                    skin=0.2, t_cap=60.0, t_min=40.0).validate(memory=False).to_dict()
    mods = [{"v_l": 0.78, "v_t": 0.30}]
    dt, every, integ = tasks.block_steps({**c, "integrator": "crank-nicolson"}, 1.0, 60.0,
                                         1.0, 20.0)
    assert integ == "verlet"  # whatever the integrator asked for
    out = tmp_path / "b.nc"
    tasks._simulate_block(str(src), mods, 1.0, 1, c, str(out))
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        got = ds.load()
    assert got.attrs["dynamics"] == "nonlinear" and got.attrs["skin"] == 0.2
    ref = simulate_nonlinear(p, st, 1.0, [Mode(1, "T", "x")], float(got.time.values[-1]),
                             dt=float(got.attrs["dt"]), sample_every=int(got.attrs["sample_every"]),
                             amplitude=c["amplitude"], progress=False, skin=0.2)
    np.testing.assert_array_equal(got.u_t_real.values, ref.u_t_real.values)
