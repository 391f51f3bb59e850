import json

import pytest

from granular_sound.cli.main import main


def run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "p.h5"
    assert main(["pack", "--n", "128", "--seed", "4", "--out", str(path), "--quiet"]) == 0
    return path


def test_pack_and_info_json(packed, capsys):
    code, out, _ = run(["info", packed, "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    for key in ("n", "phi", "box", "z", "pressure", "energy", "max_force", "n_rattlers", "seed",
                "tolerance", "jammed"):
        assert key in d
    assert d["n"] == 128 and d["seed"] == 4 and abs(d["phi"] - 0.9) < 1e-12
    assert d["jammed"] is True and d["max_force"] < 1e-9


def test_info_reports_unjammed(tmp_path, capsys):
    path = tmp_path / "loose.h5"
    assert main(["pack", "--n", "100", "--phi", "0.6", "--out", str(path), "--quiet"]) == 0
    capsys.readouterr()
    code, out, _ = run(["info", path, "--json"], capsys)
    assert json.loads(out)["jammed"] is False


def test_export_both_formats(packed, tmp_path, capsys):
    from granular_sound.io.formats import load_configuration

    for fmt in ("xyz", "gsd"):
        out = tmp_path / f"p.{fmt}"
        code, _, _ = run(["export", packed, "--format", fmt, "--out", out], capsys)
        assert code == 0 and out.exists()
        assert load_configuration(out).n == 128


@pytest.mark.parametrize(
    "args, match",
    [
        (["--n", "1"], "N = 1"),
        (["--n", "12.5"], "--n"),
        (["--n", "100", "--phi", "1.2"], "phi"),
        (["--n", "100", "--phi", "0"], "phi"),
        (["--n", "100", "--size-ratio", "0.5"], "size ratio"),
        (["--n", "100", "--fraction-large", "-0.1"], "fraction"),
        (["--n", "100", "--tolerance", "-1e-9"], "tolerance"),
        (["--n", "100", "--tolerance", "0"], "tolerance"),
    ],
)
def test_pack_bad_input(args, match, tmp_path, capsys):
    out = tmp_path / "x.h5"
    code, _, err = run(["pack", *args, "--out", out], capsys)
    assert code == 2
    assert match in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_unwritable_output(tmp_path, capsys):
    code, _, err = run(["pack", "--n", "100", "--out", tmp_path / "nodir" / "x.h5"], capsys)
    assert code == 2 and "does not exist" in err


def test_budget_leaves_no_file_and_keeps_old(tmp_path, capsys):
    out = tmp_path / "x.h5"
    out.write_bytes(b"precious")
    code, _, err = run(["pack", "--n", "200", "--max-iterations", "20", "--out", out, "--quiet"],
                       capsys)
    assert code == 2 and "--overwrite" in err  # an existing output is refused up front
    code, _, err = run(["pack", "--n", "200", "--max-iterations", "20", "--out", out, "--quiet",
                        "--overwrite"], capsys)
    assert code == 1 and "--max-iterations" in err
    assert out.read_bytes() == b"precious"


@pytest.mark.parametrize("content", [b"\x89HDF\r\n\x1a\n" + b"\0" * 30, b"garbage\n"])
def test_info_on_corrupt_file(content, tmp_path, capsys):
    path = tmp_path / "bad.h5"
    path.write_bytes(content)
    code, _, err = run(["info", path], capsys)
    assert code == 2 and err.startswith("error:") and "Traceback" not in err
    assert path.read_bytes() == content


def test_export_unknown_format(packed, tmp_path, capsys):
    code, _, err = run(["export", packed, "--format", "pdb", "--out", tmp_path / "x"], capsys)
    assert code == 2 and "gsd and xyz" in err
