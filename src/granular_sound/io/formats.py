"""Configuration files: the package's HDF5 packing, GSD (HOOMD-blue, OVITO, freud) and
extended XYZ (ASE, OVITO). Formats are described in docs/FORMATS.md.

Positions live in [0, Lx) x [0, Ly) inside the package. GSD stores positions as float32
by its specification (centred box [-L/2, L/2)), which perturbs a packing relaxed to
max |F| < 1e-9 by ~1e-7 d0 and breaks its force balance: use HDF5 or extended XYZ (17
significant digits, an exact round trip) to exchange packings for the dynamics, and GSD
for visualisation. Every writer is atomic.
"""

from __future__ import annotations

import math
import os
import shlex
from pathlib import Path

import h5py
import numpy as np

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.io.atomic import atomic_path, check_output
from granular_sound.io.values import plain
from granular_sound.jamming.contacts import check_separation
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.version import __version__

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
GSD_MAGIC = (0x65DF65DF65DF65DF).to_bytes(8, "little")
FORMAT_NAME = "granular-sound packing"
FORMAT_VERSION = 1


#: What a file's extension claims it is: its content is checked first, so a corrupt file
#: is named as what it claims to be rather than as a broken text file.
CLAIMED = {".h5": "HDF5", ".hdf5": "HDF5", ".nc": "netCDF4 (HDF5)", ".gsd": "GSD"}


def _has_hdf5_signature(fh, size: int) -> bool:
    # the superblock sits at byte 0 or, after a user block, at 512, 1024, 2048, ...
    offset = 0
    while offset + len(HDF5_MAGIC) <= size:
        fh.seek(offset)
        if fh.read(len(HDF5_MAGIC)) == HDF5_MAGIC:
            return True
        offset = 512 if offset == 0 else 2 * offset
    return False


def detect_format(path: str | os.PathLike) -> str:
    """'hdf5', 'gsd' or 'xyz', from the file's content (HDF5 signature, GSD magic number)
    before its extension: a file named .h5/.hdf5/.nc/.gsd without the signature of that
    format is refused as a corrupt file of it; InputError if missing, empty or unreadable."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"configuration file {str(p)!r} does not exist or is not a file")
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(8)
            hdf5 = _has_hdf5_signature(fh, size)
    except OSError as exc:
        raise InputError(f"configuration file {str(p)!r} cannot be read: {exc.strerror}") from exc
    if not head:
        raise InputError(f"configuration file {str(p)!r} is empty")
    if hdf5:
        return "hdf5"
    if head == GSD_MAGIC:
        return "gsd"
    claimed = CLAIMED.get(p.suffix.lower())
    if head.startswith(b"CDF"):
        raise InputError(f"{str(p)!r} is a netCDF-3 (classic) file: packings are read from "
                         "the package's HDF5, GSD or extended XYZ files")
    if claimed is not None:
        signature = "GSD magic number" if claimed == "GSD" else "HDF5 signature"
        raise InputError(f"{str(p)!r} is not a readable {claimed} file: it lacks the "
                         f"{signature} (truncated, corrupt or another format)")
    return "xyz"


# ----------------------------------------------------------------------------- HDF5
def save_packing(path: str | os.PathLike, packing: Packing, state: PackingState | None = None,
                 *, overwrite: bool = True):
    """Write the packing, its contact network, rattler mask and metadata (atomic; the
    write policy of :func:`granular_sound.io.atomic.check_output`, extension .h5/.hdf5)."""
    check_output(path, overwrite=overwrite, kind="packing")
    st = state if state is not None else analyse(packing)
    meta = dict(packing.metadata)
    tol = float(meta.get("tolerance", 1e-9))
    meta.update(
        format=FORMAT_NAME,
        format_version=FORMAT_VERSION,
        version=__version__,
        n=packing.n,
        phi=packing.phi,
        z=st.z,
        pressure=st.pressure,
        energy=st.energy,
        max_force=st.max_force,
        n_rattlers=st.n_rattlers,
        jammed=st.jammed(tol),
        packing_id=packing.identity,
    )
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("positions", data=packing.positions)
            f.create_dataset("diameters", data=packing.diameters)
            f.create_dataset("box", data=packing.box.lengths)
            g = f.create_group("contacts")
            c = st.contacts
            g.create_dataset("i", data=c.i)
            g.create_dataset("j", data=c.j)
            g.create_dataset("normal", data=c.normal)
            g.create_dataset("distance", data=c.distance)
            g.create_dataset("overlap", data=c.overlap)
            f.create_dataset("rattlers", data=st.rattlers)
            for key, value in meta.items():
                if value is None:
                    continue
                f.attrs[key] = value


def _load_hdf5(path: Path) -> Packing:
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT_NAME:
                raise InputError(
                    f"{str(path)!r} is an HDF5 file but not a granular-sound packing "
                    f"(attribute format = {f.attrs.get('format')!r})"
                )
            pos = np.array(f["positions"], dtype=np.float64)
            diam = np.array(f["diameters"], dtype=np.float64)
            lx, ly = (float(x) for x in np.array(f["box"]))
            meta = {k: plain(v) for k, v in f.attrs.items()}
    except InputError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise InputError(f"{str(path)!r} is not a readable packing file (truncated or corrupt: "
                         f"{exc})") from exc
    return _checked(path, pos, diam, lx, ly, meta)


def _checked(path, pos, diam, lx, ly, meta) -> Packing:
    """The packing of a file, refused unless every number is finite, every diameter > 0,
    the box positive, and no two disks coincide (closer than COINCIDENT_DISTANCE d0)."""
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or diam.ndim != 1 or len(pos) != len(diam) \
            or len(pos) < 2:
        raise InputError(f"{str(path)!r}: positions of shape {tuple(pos.shape)} and "
                         f"{len(diam)} diameters: need N >= 2 disks with 2D positions and one "
                         "diameter each")
    for name, arr in (("positions", pos), ("diameters", diam)):
        bad = np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))
        if bad.size:
            raise InputError(f"{str(path)!r}: {name} of disk {int(bad[0])} is "
                             f"{arr[bad[0]].tolist()} ({bad.size} disks with NaN or infinity)")
    bad = np.flatnonzero(~(diam > 0))
    if bad.size:
        raise InputError(f"{str(path)!r}: diameter of disk {int(bad[0])} is "
                         f"{float(diam[bad[0]])}; diameters must be > 0 ({bad.size} of "
                         f"{len(diam)} are not)")
    for name, value in (("Lx", lx), ("Ly", ly)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{str(path)!r}: box length {name} = {float(value)}: must be a "
                             "finite number > 0")
    box = Box(lx, ly)
    packing = Packing(box.wrap(pos[:, :2]), diam, box, meta)
    check_separation(packing.positions, packing.diameters, box, where=f"{str(path)!r}: ")
    return packing


# ------------------------------------------------------------------------------ GSD
def write_gsd(path: str | os.PathLike, packing: Packing, *, overwrite: bool = True) -> None:
    """One-frame GSD file (HOOMD schema): positions (float32, centred box), diameters,
    typeid (one type per distinct diameter) and the box (atomic; extension .gsd)."""
    import gsd.hoomd

    check_output(path, overwrite=overwrite, kind="gsd")

    diam = packing.diameters
    values, typeid = np.unique(diam, return_inverse=True)
    frame = gsd.hoomd.Frame()
    frame.particles.N = packing.n
    frame.particles.position = np.column_stack(
        [packing.positions - packing.box.lengths / 2, np.zeros(packing.n)]
    ).astype(np.float32)
    frame.particles.diameter = diam.astype(np.float32)
    frame.particles.typeid = typeid.astype(np.uint32)
    frame.particles.types = [f"d{v:.6g}" for v in values]
    frame.configuration.box = [packing.box.lx, packing.box.ly, 0.0, 0.0, 0.0, 0.0]
    frame.configuration.dimensions = 2
    with atomic_path(path) as tmp:
        with gsd.hoomd.open(str(tmp), "w") as f:
            f.append(frame)


def _load_gsd(path: Path) -> Packing:
    import gsd.fl
    import gsd.hoomd

    try:
        with gsd.fl.open(str(path), "r") as fl:
            last = fl.nframes - 1
            if last < 0:
                raise InputError(f"GSD file {str(path)!r} has no frames")
            if not fl.chunk_exists(frame=last, name="particles/diameter") and not (
                fl.chunk_exists(frame=0, name="particles/diameter")
            ):
                raise InputError(
                    f"GSD file {str(path)!r} has no particles/diameter chunk: the disks' "
                    "diameters are needed (write them with frame.particles.diameter)"
                )
        with gsd.hoomd.open(str(path), "r") as f:
            frame = f[len(f) - 1]
            pos = np.array(frame.particles.position, dtype=np.float64)
            diam = np.array(frame.particles.diameter, dtype=np.float64)
            box = np.array(frame.configuration.box, dtype=np.float64)
    except InputError:
        raise
    except Exception as exc:  # gsd raises RuntimeError/OSError/KeyError on corrupt files
        raise InputError(f"GSD file {str(path)!r} is unreadable (truncated or corrupt: "
                         f"{exc})") from exc
    if not (box[3] == 0):  # NaN fails it too
        raise InputError(f"GSD file {str(path)!r}: tilted box (xy = {float(box[3])}); only "
                         "rectangular boxes are supported")
    pos = pos[:, :2] + box[:2] / 2
    return _checked(path, pos, diam, float(box[0]), float(box[1]),
                    {"source_format": "gsd", "source": str(path)})


# ------------------------------------------------------------------------ extended XYZ
def write_xyz(path: str | os.PathLike, packing: Packing, *, overwrite: bool = True) -> None:
    """Extended XYZ (17 significant digits: an exact float64 round trip; atomic; extension
    .xyz/.extxyz)."""
    check_output(path, overwrite=overwrite, kind="xyz")
    lx, ly = float(packing.box.lx), float(packing.box.ly)
    lines = [
        str(packing.n),
        f'Lattice="{lx!r} 0 0 0 {ly!r} 0 0 0 1" Properties=species:S:1:pos:R:3:diameter:R:1 '
        f'pbc="T T F"',
    ]
    values, typeid = np.unique(packing.diameters, return_inverse=True)
    names = ["S", "L"] if len(values) == 2 else [f"X{k}" for k in range(len(values))]
    for (x, y), d, t in zip(packing.positions, packing.diameters, typeid, strict=True):
        lines.append(f"{names[t]} {x:.17g} {y:.17g} 0 {d:.17g}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _parse_comment(line: str) -> dict:
    out = {}
    try:
        tokens = shlex.split(line)
    except ValueError as exc:
        raise InputError(f"extended XYZ comment line cannot be parsed: {exc}") from exc
    for tok in tokens:
        if "=" in tok:
            k, v = tok.split("=", 1)
            out[k.strip().lower()] = v.strip()
    return out


def _fast_xyz_columns(fh, n: int, usecols: tuple[int, ...]) -> np.ndarray | None:
    """Columns ``usecols`` [n, len(usecols)] of the next n particle lines of the open text
    file ``fh``, read by pandas' C reader (at N = 2^21 the read stage takes 3.0 against
    7.5 s with numpy's reader, BENCHMARKS.md 4d; the same numbers to the last bit,
    tests/test_io.py), or None when the lines are not plainly well formed (too few, a blank
    or short one, a NaN, a count of fields that changes): the caller then reads them with
    numpy's reader, whose checks give the errors."""
    import csv

    import pandas as pd

    try:
        df = pd.read_csv(fh, sep=r"\s+", header=None, nrows=n, usecols=list(usecols),
                         dtype=np.float64, engine="c", skip_blank_lines=False,
                         quoting=csv.QUOTE_NONE)
        out = df[list(usecols)].to_numpy(dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError, KeyError):
        return None
    if out.shape != (n, len(usecols)) or np.isnan(out).any():
        return None
    return out


def _load_xyz_fast(path: Path) -> Packing | None:
    """The packing of a plainly well-formed extended XYZ file, or None (any doubt: the
    header or the lines), for ``_load_xyz`` to read the careful way."""
    try:
        with open(path, encoding="utf-8") as fh:
            head = [fh.readline().rstrip("\r\n"), fh.readline().rstrip("\r\n")]
            n = int(head[0].split()[0])
            if n <= 0:
                return None
            usecols, dscale, lat = _xyz_layout(path, head)
            xyd = _fast_xyz_columns(fh, n, usecols)
    except (OSError, UnicodeDecodeError, IndexError, ValueError, InputError):
        return None
    return None if xyd is None else _xyz_packing(path, dscale, lat, xyd)


def _load_xyz(path: Path) -> Packing:
    fast = _load_xyz_fast(path)
    if fast is not None:
        return fast
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{str(path)!r}: not HDF5, GSD or extended XYZ (binary content that "
                         "is not text)") from None
    except OSError as exc:
        raise InputError(f"{str(path)!r} cannot be read: {exc.strerror or exc}") from exc
    lines = text.splitlines()
    try:
        n = int(lines[0].split()[0])
    except (IndexError, ValueError):
        raise InputError(f"{str(path)!r}: not HDF5, GSD or extended XYZ (first line must be "
                         "the number of particles)") from None
    if len(lines) < n + 2:
        raise InputError(f"{str(path)!r}: extended XYZ file is truncated ({len(lines) - 2} "
                         f"particle lines, header says {n})")
    usecols, dscale, lat = _xyz_layout(path, lines[:2])
    try:  # numpy's parser in C: the whole read 0.33 against 0.66 s by a loop at 2^16
        xyd = np.loadtxt(lines[2 : 2 + n], dtype=np.float64, comments=None,
                         usecols=usecols, ndmin=2)
    except ValueError as exc:
        why = " ".join(str(exc).split())[:160]
        raise InputError(f"{str(path)!r}: malformed particle line in extended XYZ ({why})"
                         ) from None
    if xyd.shape[0] != n:  # loadtxt skips blank lines
        raise InputError(f"{str(path)!r}: malformed particle lines in extended XYZ: "
                         f"{n - xyd.shape[0]} of the {n} lines after the header are blank")
    return _xyz_packing(path, dscale, lat, xyd)


def _xyz_layout(path: Path, lines: list[str]):
    """(the columns x, y, size; the factor from the size column to a diameter; the lattice
    [3, 3]) from the two header lines (InputError for a bad header)."""
    info = _parse_comment(lines[1])
    if "lattice" not in info:
        raise InputError(f"{str(path)!r}: extended XYZ header has no Lattice= (the box)")
    try:
        lat = np.array(info["lattice"].split(), dtype=np.float64).reshape(3, 3)
    except ValueError:
        raise InputError(f"{str(path)!r}: Lattice= must hold 9 numbers (the box vectors), not "
                         f"{info['lattice']!r}") from None
    off = lat[:2, :2] - np.diag(np.diag(lat[:2, :2]))
    # NOTE: written so that NaN fails it (NaN > 0 is False)
    if not (np.abs(off).max() == 0 and np.abs(lat[:2, 2]).max() == 0):
        raise InputError(f"{str(path)!r}: Lattice= is not a rectangular box aligned with x, y")
    props = info.get("properties", "species:S:1:pos:R:3").split(":")
    cols, c = {}, 0
    for name, _kind, width in zip(props[0::3], props[1::3], props[2::3], strict=True):
        cols[name.lower()] = (c, int(width))
        c += int(width)
    if "pos" not in cols:
        raise InputError(f"{str(path)!r}: Properties= has no pos column")
    if "diameter" in cols:
        dcol, dscale = cols["diameter"][0], 1.0
    elif "radius" in cols:
        dcol, dscale = cols["radius"][0], 2.0
    elif "radii" in cols:
        dcol, dscale = cols["radii"][0], 2.0
    else:
        raise InputError(f"{str(path)!r}: Properties= has no diameter or radius column; the "
                         "disks' sizes are needed")
    p0 = cols["pos"][0]
    return (p0, p0 + 1, dcol), dscale, lat


def _xyz_packing(path: Path, dscale: float, lat: np.ndarray, xyd: np.ndarray) -> Packing:
    pos = np.ascontiguousarray(xyd[:, :2])
    diam = dscale * xyd[:, 2]
    return _checked(path, pos, diam, float(lat[0, 0]), float(lat[1, 1]),
                    {"source_format": "xyz", "source": str(path)})


def load_configuration(path: str | os.PathLike) -> Packing:
    """Read a packing from the package's HDF5 file, a GSD file or an extended XYZ file."""
    p = Path(path)
    fmt = detect_format(p)
    return {"hdf5": _load_hdf5, "gsd": _load_gsd, "xyz": _load_xyz}[fmt](p)
