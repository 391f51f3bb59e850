"""Writes ``_lanes.py``, the row kernels of the lean step, from one template.

    python -m granular_sound.dynamics._generate_lanes           # rewrite _lanes.py
    python -m granular_sound.dynamics._generate_lanes --check   # exit 1 if it is stale

A row kernel evaluates the contacts of row i for ``lanes`` state vectors (lanes b, b+1,
...) with ``contact_law._acc`` and finishes each lane with ``contact_law._finish_lane`` or
``_finish_flat1``. LLVM's SLP vectoriser (``accel.flags.slp_vectorize``) packs the lanes
into SIMD registers only when they are straight-line scalar code, one set of variables
per lane; numba cannot unroll that from a loop or from helpers that pass tuples of lanes
(its parfor array analysis fails with "Dimension mismatch" once they are inlined into the
parallel ``kernels._vv_steps``). So ``render`` writes each lane out from ``_loop`` (the
contact loop: one ``_acc`` per lane) and ``_row`` (loads, loop, finish), per ``ROWS``
entry; the law itself stays in ``contact_law``. tests/test_kernels.py checks that the
checked-in ``_lanes.py`` is what ``render`` returns.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

TARGET = Path(__file__).with_name("_lanes.py")
WIDTH = 100  # the project's line length
SLOTS = 6

LANE_ARGS = "i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c"
FORCE_ARGS = "i, b, offsets, neighbors, nx, ny, a, eta, q, vp, part, c, fr"
# lane widths of the force rows of record steps: groups of four, then single lanes (pairs
# and groups of eight there would double their compile time for a step in every few)
FORCE_LANES = (1, 4)


def _lane_names(n: int) -> str:
    """How a docstring names the lanes of an n-lane row."""
    return "lane b" if n == 1 else f"lanes b..b+{n - 1}"


@dataclass(frozen=True)
class Row:
    """One generated row kernel.

    ``layout``: "block" (state [n, 2, nb], lane l of row r at [r, x/y, b + l]), "vector"
    (state [n, 2, 1], lane 0 only) or "flat" (state flat, row r at 2 r). ``damped``: None
    for a runtime choice on eta != 0, else the only case the row does. ``slots``: the
    first ``SLOTS`` contacts in a loop of fixed length (undamped only). ``finish``: "lane"
    (``_finish_lane`` per lane) or "flat" (``_finish_flat1``, state written flat, with
    non-temporal stores if ``nt``) or "force" (no update: the lane's force goes to
    ``fr[0, b]``, ``fr[1, b]`` and its potential energy, a quarter of the row's sum of
    dq.K dq, to ``part[c, _P_PE, b]``: the record steps, ``kernels._vv_chunk``)."""

    name: str
    args: str
    lanes: int
    layout: str
    damped: bool | None
    doc: str
    slots: bool = False
    finish: str = "lane"


ROWS = (
    Row("_row_lane1", LANE_ARGS, 1, "block", None, """\
Lane b of row i of a lean step, in scalars (see ``kernels._lean_chunk``)."""),
    Row("_row_lane2", LANE_ARGS, 2, "block", None, """\
Lanes b, b+1 of row i: ``_row_lane4`` for two lanes (blocks of 2, 3, 6, 7 ...),
written out in scalars for the same reason (measured: a block of 2 at 2^18 took
2.9 ms per step with it, 5.1 ms as two single lanes)."""),
    Row("_row_lane4", LANE_ARGS, 4, "block", None, """\
Lanes b..b+3 of row i of a lean step, the row state in scalars: the arithmetic of
``_row_lane1`` per lane, written out for four lanes side by side so that LLVM's SLP
vectoriser packs them into SIMD registers (``kernels.vv_steps`` is compiled with it on):
one pass over a row's contacts then serves four state vectors at the cost of ~1.5."""),
    Row("_row_lane8", LANE_ARGS, 8, "block", None, """\
``_row_lane4`` for eight lanes b..b+7: one pass over the contacts loads the contact
data once for eight state vectors, and the SLP vectoriser packs each quantity into
one 512-bit register (AVX-512) or two 256-bit ones; tested bitwise against the
recording kernel like it."""),
    Row("_row_slots1", "i, offsets, neighbors, nx, ny, a, h, q, qn, w, nt", 1, "vector",
        False, """\
An undamped one-vector row (nb = 1, eta = 0) of a lean step: ``_row_lane1`` with the
first ``SLOTS`` contacts in a loop of fixed length and the rest, if any, after it.

The contact count of a row varies (3 to 8 in a jammed packing), so a loop over the
row's own contacts ends with a mispredicted branch nearly every row; one vector is
too little work per row to hide it. Here slots past the row's end repeat its last
contact with the weights a and 1 + a multiplied by 0, which adds exact zeros: the
result is the same number as ``_row_lane1``'s (tested bitwise). Measured at N = 2^16-
2^21 (BENCHMARKS.md): 15-25 % faster. Damped rows have twice the arithmetic per
contact, and there the extra slots cost more than the branch: they keep the plain
loop (``_row_damped1``). q is the [n, 2, 1] array (gathered from flat q the loop was
measured 4-6 % slower); q_next and w come flat (``kernels._flat``), written by
``_finish_flat1``.""", slots=True, finish="flat"),
    Row("_row_damped1", "i, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c, nt",
        1, "flat", True, """\
A damped one-vector row (nb = 1): ``_row_lane1`` on the flat state arrays
(``kernels._flat``), where row j is at 2 j: the gathers need no multiply by a row
stride that the compiler cannot know.""", finish="flat"),
) + tuple(Row(f"_force_lane{n}", FORCE_ARGS, n, "block", None, f"""\
The forces of {_lane_names(n)} of row i of a record step (``kernels._vv_chunk``): the
contact loop of ``_row_lane{n}`` with each lane's dq.K dq summed beside it (``_energy``),
its force written to ``fr`` [2, nb] instead of the update.""", finish="force")
          for n in FORCE_LANES)

HEADER = f'''\
"""Row kernels of the lean step (``kernels._lean_chunk``): one row's contacts for 1, 2, 4
or 8 lanes of a block, and the two one-vector rows.

Generated by ``python -m granular_sound.dynamics._generate_lanes`` from the template there
(why the lanes are written out: its docstring); do not edit. The contact law and the
velocity-Verlet update are ``contact_law._acc`` and ``_finish_lane`` / ``_finish_flat1``;
each lane runs the arithmetic of ``kernels._vv_chunk`` in the same order (bitwise the
same, tests/test_kernels.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from granular_sound.dynamics.contact_law import (
    _P_PE,
    _P_POW,
    _acc,
    _contact,
    _energy,
    _finish_flat1,
    _finish_lane,
    _pair_force,
)

SLOTS = {SLOTS}
"""``_row_slots1`` walks the first SLOTS contacts of a row in a loop of fixed length."""
'''


def _wrap(head: str, items: list[str], indent: str, tail: str = ")") -> list[str]:
    """``head`` + items joined by ", " + ``tail``, on one line if it fits in ``WIDTH``,
    else broken after ``head`` with the items filled into lines of ``indent``."""
    one = f"{head}{', '.join(items)}{tail}"
    if len(one) <= WIDTH:
        return [one]
    lines, cur = [head.rstrip()], indent
    for k, it in enumerate(items):
        piece = it + (tail if k == len(items) - 1 else ",")
        if cur != indent and len(cur) + 1 + len(piece) > WIDTH:
            lines.append(cur)
            cur = indent
        cur += ("" if cur == indent else " ") + piece
    return lines + [cur]


class _Lanes:
    """Names and state-array accesses of the lanes of one row kernel."""

    def __init__(self, row: Row):
        self.row = row
        self.n = row.lanes
        self.index = ["b"] + [f"b{l}" for l in range(1, self.n)]

    def at(self, arr: str, r: str, k: int, l: int) -> str:
        """Component k (0 x, 1 y) of lane l of row r in state array ``arr``."""
        if self.row.layout == "flat":
            return f"{arr}[2 * {r}]" if k == 0 else f"{arr}[2 * {r} + 1]"
        return f"{arr}[{r}, {k}, {'0' if self.row.layout == 'vector' else self.index[l]}]"

    def chain(self, name: str) -> str:
        return " = ".join(f"{name}{l}" for l in range(self.n)) + " = 0.0"


def _contact_head(kind: str) -> list[str]:
    """The loads of contact e that the lanes share: j, (ex, ey), a and ce = 1 + a; a
    slot past the row's end repeats its last contact with a and ce multiplied by 0."""
    if kind == "slot":
        return ["e = min(lo + np.uint64(k), hi - np.uint64(1))",
                "m = 1.0 if lo + np.uint64(k) < hi else 0.0",
                "j = np.uint32(neighbors[e])",
                "ex = nx[e]",
                "ey = ny[e]",
                "ae = a[e]",
                "ce = (1.0 + ae) * m",
                "ae = ae * m"]
    return ["j = np.uint32(neighbors[e])",
            "ex = nx[e]",
            "ey = ny[e]",
            "ae = a[e]",
            "ce = 1.0 + ae"]


def _loop(ln: _Lanes, header: str, kind: str, damped: bool, ind: str) -> list[str]:
    """The contact loop ``header`` with one ``_acc`` per lane (the template of a lane) and,
    for a force row, one ``_energy``."""
    body = ind + "    "
    out = [ind + header] + [body + s for s in _contact_head(kind)]
    for l in range(ln.n):
        dq = [f"x{l} - {ln.at('q', 'j', 0, l)}", f"y{l} - {ln.at('q', 'j', 1, l)}"]
        if damped:
            dv = [f"u{l} - {ln.at('vp', 'j', 0, l)}", f"v{l} - {ln.at('vp', 'j', 1, l)}"]
            sums = [f"sx{l}", f"sy{l}", f"tx{l}", f"ty{l}", f"pw{l}"]
            args = ["ex", "ey", "ae", "ce", "eta", *dq, *dv, *sums, "True"]
        else:
            sums = [f"sx{l}", f"sy{l}", f"tx{l}", f"ty{l}", "_"]
            args = ["ex", "ey", "ae", "ce", "0.0", *dq, "0.0", "0.0", *sums[:4], "0.0", "False"]
        out += _wrap(f"{body}{', '.join(sums)} = _acc(", args, body + "    ")
        if ln.row.finish == "force":
            out += _wrap(f"{body}pe{l} += _energy(", ["ex", "ey", "ae", *dq], body + "    ")
    return out


def _branch(ln: _Lanes, damped: bool, ind: str) -> list[str]:
    """A row's contacts, damped or not: velocity loads, loop(s), dissipated power."""
    row = ln.row
    out = []
    if damped:
        out += [f"{ind}u{l} = {ln.at('vp', 'i', 0, l)}" for l in range(ln.n)]
        out += [f"{ind}v{l} = {ln.at('vp', 'i', 1, l)}" for l in range(ln.n)]
        out.append(ind + ln.chain("pw"))
    if row.slots:
        out.append(ind + "if hi > lo:")
        out += _loop(ln, "for k in range(SLOTS):", "slot", damped, ind + "    ")
        out += _loop(ln, "for e in range(min(hi, lo + np.uint64(SLOTS)), hi):", "contact",
                     damped, ind)
    else:
        out += _loop(ln, "for e in range(lo, hi):", "contact", damped, ind)
    if damped:  # each contact is seen from both sides
        lanes = ["0"] if row.layout != "block" else ln.index
        out += [f"{ind}part[c, _P_POW, {lanes[l]}] += 0.5 * pw{l}" for l in range(ln.n)]
    return out


def _row(row: Row) -> list[str]:
    ln = _Lanes(row)
    ind = "    "
    doc = row.doc.split("\n")
    out = ["", "", '@njit(inline="always", fastmath=False)', f"def {row.name}({row.args}):"]
    out += [f'{ind}"""{doc[0]}'] + [(ind + s) if s else "" for s in doc[1:]]
    out[-1] += '"""'
    if row.damped is None:
        out.append(f"{ind}damped = eta != 0.0")
    out += [f"{ind}{ln.index[l]} = b + {l}" for l in range(1, ln.n)]
    out += [f"{ind}x{l} = {ln.at('q', 'i', 0, l)}" for l in range(ln.n)]
    out += [f"{ind}y{l} = {ln.at('q', 'i', 1, l)}" for l in range(ln.n)]
    sums = ("sx", "sy", "tx", "ty") + (("pe",) if row.finish == "force" else ())
    out += [ind + ln.chain(s) for s in sums]
    out += [f"{ind}lo = np.uint64(offsets[i])", f"{ind}hi = np.uint64(offsets[i + 1])"]
    if row.damped is None:
        out += [ind + "if damped:"] + _branch(ln, True, ind + "    ")
        out += [ind + "else:"] + _branch(ln, False, ind + "    ")
    else:
        out += _branch(ln, row.damped, ind)
    if row.finish == "force":
        for l in range(ln.n):
            out += [f"{ind}part[c, _P_PE, {ln.index[l]}] += 0.25 * pe{l}",
                    f"{ind}fr[0, {ln.index[l]}] = tx{l} - sx{l}",
                    f"{ind}fr[1, {ln.index[l]}] = ty{l} - sy{l}"]
        return out
    for l in range(ln.n):
        force = [f"x{l}", f"y{l}", f"tx{l} - sx{l}", f"ty{l} - sy{l}"]
        if row.finish == "flat":
            vpn = "vpn" if row.damped else "qn"  # not written undamped
            out += _wrap(f"{ind}_finish_flat1(", ["i", "h", str(row.damped), *force, "qn", vpn,
                                                   "w", "nt"], ind + "    ")
        else:
            out += _wrap(f"{ind}_finish_lane(", ["i", ln.index[l], "h", "damped", *force, "q",
                                                  "qn", "vpn", "w"], ind + "    ")
    return out


CN_ARGS = "i, b, offsets, neighbors, nx, ny, a, eta, h, q, v, rhs, bv, fr, damped"
#: lane widths of the Crank-Nicolson rows: groups of four, then single lanes
CN_LANES = (1, 4)


def _cn_row(n: int) -> list[str]:
    """``_cn_lane{n}``: the contact pass of ``implicit_kernels.cn_products`` for lanes
    b..b+n-1 of row i, written out per lane like the rows of the lean step."""
    ind, body = "    ", "        "
    lanes = _lane_names(n)
    ix = ["b"] + [f"b{l}" for l in range(1, n)]
    sums = ("dqx", "dqy", "dvx", "dvy", "bvx", "bvy")
    out = ["", "", '@njit(inline="always", fastmath=False)', f"def _cn_lane{n}({CN_ARGS}):",
           f'{ind}"""The products D q, D v and B v of {lanes} of row i of a Crank-Nicolson step',
           f"{ind}(``implicit_kernels.cn_products``): rhs = v - h D q - (h^2/4) D v - (h/2) B v",
           f"{ind}and, if ``damped`` (a literal), bv = B v written; (D q)_x, (D q)_y, (B v)_x,",
           f'{ind}(B v)_y to ``fr`` [4, nb] for the records."""',
           f"{ind}hh = 0.5 * h", f"{ind}h2 = 0.25 * h * h"]
    out += [f"{ind}{ix[l]} = b + {l}" for l in range(1, n)]
    for l in range(n):
        out += [f"{ind}x{l} = q[i, 0, {ix[l]}]", f"{ind}y{l} = q[i, 1, {ix[l]}]",
                f"{ind}u{l} = v[i, 0, {ix[l]}]", f"{ind}w{l} = v[i, 1, {ix[l]}]"]
    out += [ind + " = ".join(f"{s}{l}" for l in range(n)) + " = 0.0" for s in sums]
    out += [f"{ind}for e in range(offsets[i], offsets[i + 1]):"]
    out += [body + s for s in ("j = neighbors[e]", "ex = nx[e]", "ey = ny[e]", "ae = a[e]",
                               "ce = 1.0 + ae")]
    for l in range(n):
        b = ix[l]
        out += [f"{body}rx{l} = x{l} - q[j, 0, {b}]", f"{body}ry{l} = y{l} - q[j, 1, {b}]",
                f"{body}sq{l}, _, _ = _contact(ex, ey, ce, eta, rx{l}, ry{l}, 0.0, 0.0, False)",
                f"{body}gx{l}, gy{l} = _pair_force(ex, ey, ae, sq{l}, rx{l}, ry{l})",
                f"{body}dqx{l} -= gx{l}", f"{body}dqy{l} -= gy{l}",
                f"{body}ux{l} = u{l} - v[j, 0, {b}]", f"{body}uy{l} = w{l} - v[j, 1, {b}]",
                f"{body}sv{l}, _, _ = _contact(ex, ey, ce, eta, ux{l}, uy{l}, 0.0, 0.0, False)",
                f"{body}hx{l}, hy{l} = _pair_force(ex, ey, ae, sv{l}, ux{l}, uy{l})",
                f"{body}dvx{l} -= hx{l}", f"{body}dvy{l} -= hy{l}",
                f"{body}if damped:",
                f"{body}    _, edv{l}, _ = _contact(ex, ey, ce, eta, 0.0, 0.0, ux{l}, uy{l}, True)",
                f"{body}    bvx{l} += edv{l} * ex", f"{body}    bvy{l} += edv{l} * ey"]
    for l in range(n):
        b = ix[l]
        out += [f"{ind}rhs[i, 0, {b}] = u{l} - h * dqx{l} - h2 * dvx{l} - hh * bvx{l}",
                f"{ind}rhs[i, 1, {b}] = w{l} - h * dqy{l} - h2 * dvy{l} - hh * bvy{l}",
                f"{ind}if damped:", f"{ind}    bv[i, 0, {b}] = bvx{l}",
                f"{ind}    bv[i, 1, {b}] = bvy{l}",
                f"{ind}fr[0, {b}] = dqx{l}", f"{ind}fr[1, {b}] = dqy{l}",
                f"{ind}fr[2, {b}] = bvx{l}", f"{ind}fr[3, {b}] = bvy{l}"]
    return out


def render() -> str:
    """The text of ``_lanes.py``."""
    lines = HEADER.rstrip("\n").split("\n")
    for row in ROWS:
        lines += _row(row)
    for n in CN_LANES:
        lines += _cn_row(n)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    current = TARGET.read_text() if TARGET.exists() else None
    if "--check" in argv:
        if current != text:
            print(f"{TARGET} is stale: run python -m granular_sound.dynamics._generate_lanes")
            return 1
        return 0
    if current != text:
        TARGET.write_text(text)
        # numba stamps a cached kernel by its own file only: kernels.py's cache inlines
        # these rows and would not see the new ones
        for f in (TARGET.parent / "__pycache__").glob("kernels.*.nb[ic]"):
            f.unlink()
        print(f"wrote {TARGET}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
