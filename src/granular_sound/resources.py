"""The machine's memory, and what each computation will need of it (pure arithmetic).

Every command estimates the memory its parameters need before it starts and refuses what
cannot fit (:func:`check_memory`, an :class:`~granular_sound.errors.InputError` that gives
the estimate and the memory available), instead of failing minutes later with numpy's
``ArrayMemoryError`` or being killed by the kernel.

The memory available is the smallest of the machine's physical memory
(``SC_PHYS_PAGES * SC_PAGE_SIZE``), the control group's limit (``memory.max``, cgroup v1's
``memory.limit_in_bytes``) and the environment variable ``GRANULAR_SOUND_MEMORY`` (bytes, or
with a suffix K, M, G, T: a share of a cluster node, say). The estimates are rough, from the
arrays each stage allocates and peak resident sizes measured at N = 16384, 65536 and
2^20 on x86-64 (numba backend): they are meant to tell 10^6 disks from 10^12, not 3 GB from 4 GB.

This module imports nothing heavy (no numpy), so ``reproduce --dump-config`` stays light.
"""

from __future__ import annotations

import math
import os

from granular_sound.errors import InputError

#: Bytes per disk of each stage (peak resident size above the interpreter's, measured at
#: N = 16384, 65536 and 2^20 and rounded up).
PACK_BYTES_PER_DISK = 1500  # FIRE: positions, velocities, forces, cell and neighbour lists
LOAD_BYTES_PER_DISK = 600  # a packing read and analysed: contacts, rattlers, forces
OPERATOR_BYTES_PER_DISK = 400  # the contact operator and the backend's copies of it
MATRIX_BYTES_PER_DISK = 1200  # D and B as CSR (2 x 2 blocks) and their COO assembly
MODULI_DIRECT_BYTES_PER_DISK = 20000  # sparse LU of the Hessian (fill-in; 9.4 kB at 65536)
MODULI_ITERATIVE_BYTES_PER_DISK = 3000  # AMG hierarchy and CG vectors (2.2 kB measured at 2^20)
#: Bytes per (disk x mode) of the integrator's state: q, vp, w, forces, phases.
STATE_BYTES_PER_DISK_MODE = 100
#: Bytes per recorded value (records, the Dataset built from them, netCDF write buffers).
RECORD_BYTES = 8 * 3
RECORD_FIELDS = 8  # per mode and record: u_L, u_T (complex), KE, PE, W, |Dq|^2


def format_bytes(n: float) -> str:
    """'1.5 GB', '12 TB', ... (decimal units, 3 significant digits)."""
    n = float(n)
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if abs(n) < 1000 or unit == "EB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} EB"  # pragma: no cover


def _parse_bytes(text: str) -> int | None:
    text = text.strip().upper().removesuffix("B")
    scale = 1
    for suffix, mult in (("K", 1e3), ("M", 1e6), ("G", 1e9), ("T", 1e12)):
        if text.endswith(suffix):
            text, scale = text[:-1], mult
            break
    try:
        value = float(text) * scale
    except ValueError:
        return None
    return int(value) if math.isfinite(value) and value > 0 else None


def physical_memory() -> int | None:
    """The machine's physical memory in bytes (None where the platform does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        pass
    try:
        import psutil

        return int(psutil.virtual_memory().total)
    except Exception:  # noqa: BLE001 - psutil missing or unsupported platform
        return None


def _cgroup_limit() -> int | None:
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:  # "max" or a huge number: no limit
            return int(text)
    return None


def available_memory() -> tuple[int | None, str]:
    """(bytes, where the figure comes from): the smallest of the physical memory, the
    cgroup limit and ``GRANULAR_SOUND_MEMORY``; (None, ...) when none is known."""
    found = []
    env = os.environ.get("GRANULAR_SOUND_MEMORY")
    if env:
        value = _parse_bytes(env)
        if value is None:
            raise InputError(f"GRANULAR_SOUND_MEMORY = {env!r}: give a number of bytes > 0, "
                             "optionally with a suffix K, M, G or T")
        found.append((value, "GRANULAR_SOUND_MEMORY"))
    limit = _cgroup_limit()
    if limit is not None:
        found.append((limit, "the control group's memory limit"))
    phys = physical_memory()
    if phys is not None:
        found.append((phys, "this machine's physical memory"))
    if not found:
        return None, "unknown"
    return min(found)


def check_memory(need: float, what: str) -> None:
    """InputError when ``need`` bytes (an estimate) exceed the memory available.

    ``what`` says what needs them, e.g. "a packing of N = 1e12 disks"."""
    if not (need >= 0):  # NaN or a negative estimate: a bug, not the user's
        raise ValueError(f"memory estimate {need!r} for {what}")
    have, source = available_memory()
    if have is not None and need > have:
        raise InputError(f"{what} needs about {format_bytes(need)} of memory; {source} is "
                         f"{format_bytes(have)}: choose a smaller size")


# --------------------------------------------------------------------------- estimates
def packing_bytes(n: float) -> float:
    """Making a packing of ``n`` disks by FIRE (and analysing it)."""
    return float(n) * (PACK_BYTES_PER_DISK + LOAD_BYTES_PER_DISK)


def loaded_bytes(n: float) -> float:
    """Reading a packing of ``n`` disks and analysing its contacts."""
    return float(n) * LOAD_BYTES_PER_DISK


def records_bytes(n_modes: float, n_records: float) -> float:
    """The records of one run: RECORD_FIELDS values per mode and record, held ~3 times."""
    return float(n_modes) * float(n_records) * RECORD_FIELDS * RECORD_BYTES


def run_bytes(n: float, n_modes: float, n_records: float, n_snapshots: float = 0) -> float:
    """A run of ``n_modes`` standing waves on ``n`` disks with ``n_records`` records and
    ``n_snapshots`` full snapshots (positions and velocities of every disk, per mode)."""
    n, nb = float(n), float(n_modes)
    return (loaded_bytes(n) + n * OPERATOR_BYTES_PER_DISK + n * nb * STATE_BYTES_PER_DISK_MODE
            + records_bytes(nb, n_records) + float(n_snapshots) * nb * n * 2 * 2 * 8 * 3)


def matrices_bytes(n: float) -> float:
    """Assembling D and B (sparse) for ``n`` disks."""
    return loaded_bytes(n) + float(n) * MATRIX_BYTES_PER_DISK


def moduli_bytes(n: float, direct: bool = True) -> float:
    """The static moduli of ``n`` disks: a direct sparse solve (its fill-in grows a little
    faster than n: scaled by log2(n)/17 above 2^17) or AMG-preconditioned CG."""
    n = float(n)
    if not direct:
        return loaded_bytes(n) + n * MODULI_ITERATIVE_BYTES_PER_DISK
    fill = max(1.0, math.log2(max(n, 2.0)) / 17.0)
    return loaded_bytes(n) + n * MODULI_DIRECT_BYTES_PER_DISK * fill


def dos_bytes(n: float, exact: bool, vectors: int = 16, points: int = 1000) -> float:
    """The density of states of ``n`` disks: dense eigenvalues (``exact``: the 2n x 2n
    matrix and LAPACK's work space) or the kernel polynomial method (``vectors`` random
    vectors of length 2n, three of them live per Chebyshev step, and the grid)."""
    n = float(n)
    base = loaded_bytes(n) + n * OPERATOR_BYTES_PER_DISK
    if exact:
        return base + 3.0 * (2.0 * n) ** 2 * 8
    return base + 6.0 * float(vectors) * 2.0 * n * 8 + 4.0 * float(points) * 8


def analysis_bytes(n_values: float, n_groups: float = 0, n_time: float = 0) -> float:
    """Analysing run files holding ``n_values`` recorded numbers in all (each read as
    float64, its complex series and the spectra: ~6 copies), with ``n_groups`` groups on a
    common time axis of ``n_time`` points (VAF, its error, spectrum: ~4 arrays each)."""
    return 6.0 * 8 * float(n_values) + 4.0 * 8 * float(n_groups) * float(n_time)
