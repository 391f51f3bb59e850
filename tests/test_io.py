import re

import h5py
import numpy as np
import pytest

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.io.formats import (
    load_configuration,
    save_packing,
    write_gsd,
    write_xyz,
)
from granular_sound.jamming.packing import Packing, analyse


@pytest.fixture(scope="module")
def rect_packing():
    from granular_sound.jamming.packing import make_packing

    return make_packing(150, seed=2, aspect_ratio=1.5)


def test_hdf5_round_trip_exact(tmp_path, rect_packing):
    p = rect_packing
    path = tmp_path / "p.h5"
    save_packing(path, p)
    q = load_configuration(path)
    assert np.array_equal(q.positions, p.positions)
    assert np.array_equal(q.diameters, p.diameters)
    assert (q.box.lx, q.box.ly) == (p.box.lx, p.box.ly)
    st = analyse(p)
    with h5py.File(path) as f:
        assert f.attrs["seed"] == 2 and f.attrs["version"]
        assert f.attrs["z"] == pytest.approx(st.z)
        assert np.array_equal(f["contacts/i"][:], st.contacts.i)
        assert f["rattlers"][:].sum() == st.n_rattlers
        for key in ("iterations", "max_force", "pressure", "energy", "wall_time", "tolerance"):
            assert key in f.attrs
    assert not list(tmp_path.glob(".*tmp"))  # the temporary file was renamed away


def test_xyz_round_trip_exact(tmp_path, rect_packing):
    p = rect_packing
    write_xyz(tmp_path / "p.xyz", p)
    q = load_configuration(tmp_path / "p.xyz")
    assert np.array_equal(q.positions, p.positions)
    assert np.array_equal(q.diameters, p.diameters)
    assert q.box == p.box


def test_gsd_round_trip_float32(tmp_path, rect_packing):
    p = rect_packing
    write_gsd(tmp_path / "p.gsd", p)
    q = load_configuration(tmp_path / "p.gsd")
    err = np.abs(p.box.minimum_image(q.positions - p.positions)).max()
    assert 0 < err < 1e-5  # float32 storage, by the GSD specification
    assert np.allclose(q.diameters, p.diameters, rtol=1e-7)
    assert q.box.lx == pytest.approx(p.box.lx, rel=1e-7)


def test_file_written_by_gsd_package_reads(tmp_path):
    import gsd.hoomd

    frame = gsd.hoomd.Frame()
    frame.particles.N = 3
    frame.particles.position = np.array([[-1, -1, 0], [0.5, 0, 0], [2, 1, 0]], np.float32)
    frame.particles.diameter = np.array([1.0, 1.2, 0.8], np.float32)
    frame.particles.types = ["A"]
    frame.configuration.box = [6, 4, 0, 0, 0, 0]
    with gsd.hoomd.open(str(tmp_path / "h.gsd"), "w") as f:
        f.append(frame)
    q = load_configuration(tmp_path / "h.gsd")
    assert np.allclose(q.positions, [[2, 1], [3.5, 2], [5, 3]])
    assert q.box == Box(6.0, 4.0)


def test_gsd_without_diameters_refused(tmp_path):
    import gsd.hoomd

    frame = gsd.hoomd.Frame()
    frame.particles.N = 2
    frame.particles.position = np.zeros((2, 3), np.float32)
    frame.particles.types = ["A"]
    frame.configuration.box = [6, 4, 0, 0, 0, 0]
    with gsd.hoomd.open(str(tmp_path / "nod.gsd"), "w") as f:
        f.append(frame)
    with pytest.raises(InputError, match="diameter"):
        load_configuration(tmp_path / "nod.gsd")


def test_file_written_by_ase_reads(tmp_path):
    ase = pytest.importorskip("ase")
    from ase.io import write

    atoms = ase.Atoms("H3", positions=[[0.5, 0.5, 0], [1.5, 0.7, 0], [3.0, 2.5, 0]],
                      cell=[4.0, 3.0, 1.0], pbc=[True, True, False])
    atoms.new_array("diameter", np.array([1.0, 1.25, 0.75]))
    write(tmp_path / "ase.xyz", atoms, format="extxyz")
    q = load_configuration(tmp_path / "ase.xyz")
    assert np.allclose(q.positions, [[0.5, 0.5], [1.5, 0.7], [3.0, 2.5]], atol=1e-12)
    assert np.allclose(q.diameters, [1.0, 1.25, 0.75])
    assert q.box == Box(4.0, 3.0)


def test_radius_column_and_wrapping(tmp_path):
    (tmp_path / "r.xyz").write_text(
        '2\nLattice="5 0 0 0 4 0 0 0 1" Properties=species:S:1:pos:R:3:radius:R:1\n'
        "A -0.5 1 0 0.5\nA 6 2 0 0.6\n"
    )
    q = load_configuration(tmp_path / "r.xyz")
    assert np.allclose(q.positions, [[4.5, 1], [1, 2]])
    assert np.allclose(q.diameters, [1.0, 1.2])


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "empty"),
        (b"\x89HDF\r\n\x1a\n" + b"\0" * 40, "truncated or corrupt"),
        ((0x65DF65DF65DF65DF).to_bytes(8, "little") + b"\1" * 20, "unreadable"),
        (b"3\nLattice=\"5 0 0 0 4 0 0 0 1\" Properties=species:S:1:pos:R:3:diameter:R:1\n"
         b"A 1 1 0 1\n", "truncated"),
        (b"2\nno lattice here\nA 1 1 0\nA 2 2 0\n", "Lattice"),
        (b"2\nLattice=\"5 0 0 0 4 0 0 0 1\" Properties=species:S:1:pos:R:3\nA 1 1 0\nA 2 2 0\n",
         "diameter"),
        (b"hello world\n", "not HDF5, GSD or extended XYZ"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path, content, match):
    path = tmp_path / "bad"
    path.write_bytes(content)
    with pytest.raises(InputError, match=match):
        load_configuration(path)


def test_hdf5_that_is_not_a_packing(tmp_path):
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(InputError, match="not a granular-sound packing"):
        load_configuration(tmp_path / "other.h5")


def test_any_diameters_accepted(tmp_path):
    rng = np.random.default_rng(0)
    box = Box(12.0, 8.0)
    p = Packing(rng.random((50, 2)) * box.lengths, rng.uniform(0.5, 1.5, 50), box)
    write_xyz(tmp_path / "poly.xyz", p)
    q = load_configuration(tmp_path / "poly.xyz")
    assert np.array_equal(q.diameters, p.diameters)


# -------------------------------------------------- content before extension, plain numbers
@pytest.mark.parametrize("suffix, claimed", [(".h5", "HDF5"), (".hdf5", "HDF5"),
                                             (".nc", "netCDF4 \\(HDF5\\)"), (".gsd", "GSD")])
def test_corrupt_file_named_as_what_it_claims_to_be(tmp_path, suffix, claimed):
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(InputError, match=f"not a readable {claimed} file"):
        load_configuration(path)


def test_format_read_from_content_before_extension(tmp_path, rect_packing):
    save_packing(tmp_path / "p.h5", rect_packing)
    write_xyz(tmp_path / "p.xyz", rect_packing)
    (tmp_path / "hdf5-named.xyz").write_bytes((tmp_path / "p.h5").read_bytes())
    (tmp_path / "xyz-named.dat").write_bytes((tmp_path / "p.xyz").read_bytes())
    for name in ("hdf5-named.xyz", "xyz-named.dat"):
        q = load_configuration(tmp_path / name)
        assert np.array_equal(q.positions, rect_packing.positions)


def test_bad_numbers_are_shown_as_plain_numbers(tmp_path):
    head = 'Lattice="5 0 0 0 4 0 0 0 1" Properties=species:S:1:pos:R:3:diameter:R:1'
    (tmp_path / "neg.xyz").write_text(f"2\n{head}\nA 1 1 0 1\nA 3 3 0 -1.17\n")
    with pytest.raises(InputError, match="diameter of disk 1 is -1.17;") as info:
        load_configuration(tmp_path / "neg.xyz")
    assert "np.float64" not in str(info.value)
    (tmp_path / "nan.xyz").write_text(f"2\n{head}\nA 1 nan 0 1\nA 3 3 0 1\n")
    with pytest.raises(InputError, match="positions of disk 0 is \\[1.0, nan\\]"):
        load_configuration(tmp_path / "nan.xyz")
    lattice = 'Lattice="5 nan 0 0 4 0 0 0 1" Properties=species:S:1:pos:R:3:diameter:R:1'
    (tmp_path / "tilt.xyz").write_text(f"2\n{lattice}\nA 1 1 0 1\nA 3 3 0 1\n")
    with pytest.raises(InputError, match="not a rectangular box"):  # NaN is not 0
        load_configuration(tmp_path / "tilt.xyz")


@pytest.mark.parametrize("line, why", [("A 3 3 0", "usecols|column"), ("A 3 x 0 1", "'x'"),
                                       ("A 3 3", "usecols|column"), ("", "1 of the 2 lines"),
                                       ("   ", "1 of the 2 lines")])
def test_malformed_particle_lines_are_refused(tmp_path, line, why):
    """A particle line with too few columns, a word where a number belongs, or blank (which
    numpy's reader would skip, reading one disk too few): one line of error naming the
    file, before any packing is made."""
    head = 'Lattice="5 0 0 0 4 0 0 0 1" Properties=species:S:1:pos:R:3:diameter:R:1'
    (tmp_path / "bad.xyz").write_text(f"2\n{head}\nA 1 1 0 1\n{line}\n")
    with pytest.raises(InputError, match="malformed particle line") as info:
        load_configuration(tmp_path / "bad.xyz")
    assert "bad.xyz" in str(info.value) and "\n" not in str(info.value)
    assert re.search(why, str(info.value))


def test_xyz_with_extra_columns_and_hashes_reads_the_named_ones(tmp_path):
    """Columns are found from Properties= (here velocities between species and pos, and a
    trailing word), and a '#' in a line is data, not a comment."""
    head = ('Lattice="5 0 0 0 4 0 0 0 1" '
            'Properties=species:S:1:velo:R:2:pos:R:3:radius:R:1:tag:S:1')
    (tmp_path / "x.xyz").write_text(f"2\n{head}\nA 9 9 1 1.5 0 0.5 #a\nB 9 9 3 2.5 0 0.6 b\n")
    q = load_configuration(tmp_path / "x.xyz")
    assert np.array_equal(q.positions, [[1.0, 1.5], [3.0, 2.5]])
    assert np.array_equal(q.diameters, [1.0, 1.2])


@pytest.mark.parametrize("writer, name", [(save_packing, "p.xyz"), (write_xyz, "p.h5"),
                                          (write_gsd, "p.xyz")])
def test_writers_refuse_a_wrong_extension(tmp_path, rect_packing, writer, name):
    with pytest.raises(InputError, match="files end in"):
        writer(tmp_path / name, rect_packing)
    assert not (tmp_path / name).exists()


def test_writers_refuse_an_existing_file_without_overwrite(tmp_path, rect_packing):
    from granular_sound.errors import OutputExists

    path = tmp_path / "p.h5"
    path.write_bytes(b"old")
    with pytest.raises(OutputExists):
        save_packing(path, rect_packing, overwrite=False)
    assert path.read_bytes() == b"old"
    save_packing(path, rect_packing)  # the library's writers replace by default
    assert load_configuration(path).n == rect_packing.n


def test_xyz_fast_reader_gives_the_numbers_of_python_float(tmp_path):
    """The particle columns come from pandas' C reader when the lines are well formed: every
    number must be the double Python's float() (correctly rounded) gives, whatever the
    writer's format (17 digits, fewer, exponents, subnormals, signed zeros), and the same
    array numpy's reader gives."""
    from granular_sound.io.formats import _fast_xyz_columns

    rng = np.random.default_rng(3)
    vals = np.concatenate([rng.random(300) * 10.0 ** rng.integers(-8, 4, 300),
                           [0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1e-300, 0.1, 1 / 3]])
    fmts = [lambda v: repr(float(v)), lambda v: f"{v:.17g}", lambda v: f"{v:.6e}",
            lambda v: f"{v:.15g}", lambda v: f"{v:.3f}"]
    rows = [f"A {fmts[k % 5](v)} {fmts[(k + 1) % 5](vals[-1 - k])} 0 {1.0 + (k % 7) / 10!r}"
            for k, v in enumerate(vals)]
    head = 'Lattice="50 0 0 0 40 0 0 0 1" Properties=species:S:1:pos:R:3:diameter:R:1'
    path = tmp_path / "f.xyz"
    path.write_text(f"{len(rows)}\n{head}\n" + "\n".join(rows) + "\n")
    fast = _columns(_fast_xyz_columns, path, len(rows))
    assert fast is not None
    want = np.array([[float(w) for w in (r.split()[1], r.split()[2], r.split()[4])]
                     for r in rows])
    assert np.array_equal(fast.view(np.int64), want.view(np.int64))  # bits, zeros' signs
    slow = np.loadtxt(rows, usecols=(1, 2, 4), comments=None)
    assert np.array_equal(slow.view(np.int64), want.view(np.int64))
    # lines that are not plainly well formed go to numpy's reader (and its errors)
    for bad in ("A 1 1 0 1\n\nA 2 2 0 1\n", "A 1 1 0 1\nA 2 2 0\n", "A 1 nan 0 1\nA 2 2 0 1\n",
                "A 1 1 0 1\n"):
        path.write_text(f"2\n{head}\n{bad}")
        assert _columns(_fast_xyz_columns, path, 2) is None
    # and load_configuration reads a whole file so, to the bits (disks 2 d0 apart)
    grid = [(2.0 * (k % 20) + 1 + rng.random(), 2.0 * (k // 20) + 1 + rng.random())
            for k in range(200)]
    rows = [f"A {fmts[k % 5](x)} {fmts[(k + 2) % 5](y)} 0 1.0" for k, (x, y) in
            enumerate(grid)]
    path.write_text(f"{len(rows)}\n{head}\n" + "\n".join(rows) + "\n")
    want = np.array([[float(r.split()[1]), float(r.split()[2])] for r in rows])
    q = load_configuration(path)
    assert np.array_equal(q.positions.view(np.int64), want.view(np.int64))


def _columns(reader, path, n):
    with open(path, encoding="utf-8") as fh:
        fh.readline()
        fh.readline()
        return reader(fh, n, (1, 2, 4))
