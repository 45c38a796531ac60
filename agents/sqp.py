"""``sqp-native``: the testbed's own Gauss–Newton SQP of the stage-wise OCP, in C, on hpipm's own interface.

The same iteration as ``sqp-hpipm`` (casadi's ``sqpmethod`` with hpipm): the Gauss–Newton Hessian of
:func:`agents.solvers.gauss_newton_hessian`, the L1 merit, the Armijo backtracking and the convergence test on the
primal and dual infeasibility. What differs is where it runs: ``agents/sqp_native.c`` is compiled once per OCP
together with the casadi-generated Jacobian, Hessian and (f, g) functions, and reads and writes the stage
blocks of hpipm's QP in place. ``sqpmethod`` converts its sparse QP into hpipm's stages on every QP (about
0.2 ms of a 0.6–0.7 ms QP, docs/speed.md) and calls back into Python on every evaluation; here a solve is one
call.

The library is built with gcc and cached like the compiled Jacobian (:mod:`agents.build`), keyed by the
NLP, the casadi version, the sources and the flags, with the problem's stage layout beside it (``sqp-<key>.npz``),
so that a cached build costs no graph of the Jacobian or the Hessian. It links the ``libhpipm`` and
``libblasfeo`` of casadi's own wheel (its BLASFEO is the generic, portable build: hpipm there takes about
0.14 ms an interior-point iteration on this QP, docs/speed.md), or, where a user has installed it and the CPU
runs it, their Haswell build (:mod:`agents.hpipm`, ``ocp.solver.hpipm``).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import inspect
import logging
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from agents import build, hpipm
from agents.build import COMPILER_FLAGS, CompileError, build_lock, cache_dir, compile_library, save_arrays
from agents.config import HpipmChoice
from agents.hpipm import HpipmBuild, Library

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("sqp_native.c")

# sqp_native.c's return codes, as the statuses of casadi's sqpmethod (NlpSolver reads them the same way)
STATUS = {
    0: "Solve_Succeeded",
    1: "Maximum_Iterations_Exceeded",
    2: "Search_Direction_Becomes_Too_Small",
    3: "User_Requested_Stop",
    4: "QP_Failed",
    5: "Evaluation_Failed",
}


class NativeSqpUnavailable(RuntimeError):
    """The library could not be built or loaded (no compiler, no hpipm in casadi's wheel)."""


_I = ctypes.c_int
_D = ctypes.c_double
_PI = ctypes.POINTER(ctypes.c_int)
_PD = ctypes.POINTER(ctypes.c_double)


class _Problem(ctypes.Structure):
    """``problem`` of sqp_native.c, field for field."""

    _fields_ = [
        ("N", _I), ("nw", _I), ("ng_rows", _I), ("np", _I),
        ("nx", _PI), ("nu", _PI), ("nbx", _PI), ("nbu", _PI), ("ng", _PI),
        ("xo", _PI), ("uo", _PI), ("go", _PI), ("co", _PI),
        ("lbw", _PD), ("ubw", _PD), ("lbg", _PD), ("ubg", _PD),
        ("nbox", _I), ("box_w", _PI), ("box_lb_mask", _PD), ("box_ub_mask", _PD),
        ("idxbx", _PI), ("idxbu", _PI),
        ("ncon", _I), ("con_rows", _PI), ("con_lb_mask", _PD), ("con_ub_mask", _PD),
        ("jac_nnz", _I), ("hess_nnz", _I), ("jac_col", _PI), ("jac_row", _PI),
        ("jac_dest", _PI), ("hess_dest", _PI), ("jac_sign", _PD),
        ("nblk", _I),
        ("A_off", _PI), ("B_off", _PI), ("Q_off", _PI), ("S_off", _PI), ("R_off", _PI), ("C_off", _PI),
        ("D_off", _PI),
    ]


# hpipm's IPM starts warm (from the previous QP of the same solve) below this primal infeasibility, after a full
# step: where the SQP is about to converge. Measured on 238 DMPC instances of the paper (docs/speed.md): 30 % fewer
# IPM iterations, the same SQP iterations; a cold start's early QPs, started warm with neither this gate nor the
# cold redo of a QP that does not converge, misled its SQP to the limit.
QP_WARM_START_BELOW = 1e-3


@dataclass(frozen=True)
class NativeResult:
    """One solve: the last iterate, its multipliers and constraints, and how it ended (``qp_warm``: its QPs the IPM
    started warm, ``qp_warm_redone``: those of them that did not converge and were solved again cold)."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    g: np.ndarray
    status: str
    iterations: int
    qp_iterations: int
    qp_warm: int = 0
    qp_warm_redone: int = 0


def _functions(pb) -> list[ca.Function]:  # noqa: ANN001 (agents.ocp.StagedProblem; solvers imports this module)
    from agents.solvers import gauss_newton_hessian

    w, p, f, g = pb.nlp["x"], pb.nlp["p"], pb.nlp["f"], pb.nlp["g"]
    jac = ca.Function("sqp_jac", [w, p], [f, ca.gradient(f, w), g, ca.jacobian(g, w)])
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", g.numel())
    hess = ca.Function("sqp_hess", [w, p, lam_f, lam_g], [gauss_newton_hessian(pb)(w, p, lam_f, lam_g)])
    fg = ca.Function("sqp_fg", [w, p], [f, g])
    return [jac, hess, fg]


@functools.lru_cache(maxsize=16)  # per problem object: the LocalOcps of one configuration share theirs
def _key(pb, hp: HpipmBuild) -> str:  # noqa: ANN001
    """The cache key of a problem's library and layout: everything they are made from (``hp``: the hpipm it
    links, with its compiler arguments; not :mod:`agents.hpipm`'s text, whose other edits change no library).

    The Jacobian and the Hessian are derived from (f, g) and the equality rows by this module and
    ``gauss_newton_hessian``, so (f, g) is hashed, not them: serialising those graphs took 0.46 s an agent, and
    a run builds an OCP per agent (the stress sweep 540)."""
    from agents.solvers import gauss_newton_hessian

    fg = ca.Function("sqp_fg", [pb.nlp["x"], pb.nlp["p"]], [pb.nlp["f"], pb.nlp["g"]])
    structure = repr((pb.n, list(pb.nx), list(pb.nu), list(pb.ng), list(pb.equality)))
    finite = b"".join(np.isfinite(np.asarray(v, dtype=float)).tobytes() for v in (pb.lbw, pb.ubw, pb.lbg, pb.ubg))
    digest = hashlib.sha256("|".join([fg.serialize(), ca.__version__, SOURCE.read_text(),
                                      Path(__file__).read_text(), Path(build.__file__).read_text(),
                                      inspect.getsource(gauss_newton_hessian), structure, repr(hp),
                                      *hp.compile_args(), *COMPILER_FLAGS]).encode() + finite)
    return digest.hexdigest()[:20]


def _library(pb, key: str, hp: HpipmBuild) -> tuple[Path, dict[str, np.ndarray]]:  # noqa: ANN001
    """The compiled library of ``pb`` and its stage layout, from the cache or built now (under a lock).

    Raises:
        ValueError: the problem is not stage-wise (checked before anything is compiled).
        NativeSqpUnavailable: no compiler, or it failed.
    """
    lib = cache_dir() / f"sqp-{key}.so"
    layout_file = lib.with_suffix(".npz")
    if lib.exists() and layout_file.exists():  # the layout is written after the library
        with np.load(layout_file) as saved:
            return lib, dict(saved)
    functions = _functions(pb)
    layout = _layout(pb, functions)  # refuses a problem hpipm cannot take before compiling it
    with build_lock(lib):
        if not (lib.exists() and layout_file.exists()):
            try:
                compile_library(lib, functions, sources=(SOURCE,), args=hp.compile_args())
            except CompileError as exc:
                raise NativeSqpUnavailable(f"could not compile {SOURCE.name}: {exc}") from None
            save_arrays(layout_file, layout)  # a reader without the lock takes the library once both are there
    return lib, layout


def _layout(pb, functions: list[ca.Function]) -> dict[str, np.ndarray]:  # noqa: ANN001
    """The index maps of ``problem`` in sqp_native.c (all but the bounds, which are ``pb``'s)."""
    n, nx, nu, ng = pb.n, pb.nx, pb.nu, pb.ng
    xo, uo, go, co = [], [], [], []
    var = row = 0
    for k in range(n + 1):
        xo.append(var)
        var += nx[k]
        uo.append(var)
        var += nu[k]
        if k < n:
            go.append(row)
            row += nx[k + 1]
        co.append(row)
        row += ng[k]
    nw, nr = len(pb.lbw), len(pb.lbg)
    if var != nw or row != nr:
        raise ValueError(f"stage layout covers {var} of {nw} variables and {row} of {nr} rows")
    stage_of = np.empty(nw, dtype=int)
    local = np.empty(nw, dtype=int)
    is_u = np.zeros(nw, dtype=bool)
    for k in range(n + 1):
        stage_of[xo[k]:xo[k] + nx[k]], local[xo[k]:xo[k] + nx[k]] = k, np.arange(nx[k])
        stage_of[uo[k]:uo[k] + nu[k]], local[uo[k]:uo[k] + nu[k]] = k, np.arange(nu[k])
        is_u[uo[k]:uo[k] + nu[k]] = True
    # the block buffer: per stage A (nx+ × nx), B (nx+ × nu), Q, S (nu × nx), R, C (ng × nx), D (ng × nu)
    offsets: dict[str, list[int]] = {name: [] for name in "ABQSRCD"}
    size = 0
    for k in range(n + 1):
        nxn = nx[k + 1] if k < n else 0
        for name, rows, cols in (("A", nxn, nx[k]), ("B", nxn, nu[k]), ("Q", nx[k], nx[k]),
                                 ("S", nu[k], nx[k]), ("R", nu[k], nu[k]), ("C", ng[k], nx[k]),
                                 ("D", ng[k], nu[k])):
            offsets[name].append(size)
            size += rows * cols
    # where each Jacobian nonzero goes: gap rows of stage k: -A, -B, +I on x_k+1 (checked); stage rows: C, D
    jac_sp = functions[0].sparsity_out(3)
    jrow, jcol = np.array(jac_sp.get_triplet()[0]), np.array(jac_sp.get_triplet()[1])
    row_stage = np.empty(nr, dtype=int)
    row_local = np.empty(nr, dtype=int)
    row_gap = np.zeros(nr, dtype=bool)
    for k in range(n + 1):
        if k < n:
            row_stage[go[k]:go[k] + nx[k + 1]], row_local[go[k]:go[k] + nx[k + 1]] = k, np.arange(nx[k + 1])
            row_gap[go[k]:go[k] + nx[k + 1]] = True
        row_stage[co[k]:co[k] + ng[k]], row_local[co[k]:co[k] + ng[k]] = k, np.arange(ng[k])
    jac_dest = np.full(len(jrow), -1)
    jac_sign = np.ones(len(jrow))
    identity: list[int] = []
    for i, (r, c) in enumerate(zip(jrow, jcol, strict=True)):
        k, kc, rl, cl = row_stage[r], stage_of[c], row_local[r], local[c]
        if row_gap[r] and kc == k + 1 and not is_u[c]:
            identity.append(i)  # the +I of x_(k+1): hpipm's dynamics carry it implicitly
        elif kc != k:
            raise ValueError(f"constraint row {r} (stage {k}) touches variable {c} of stage {kc}")
        elif row_gap[r]:
            height = nx[k + 1]
            jac_dest[i] = (offsets["B" if is_u[c] else "A"][k]) + rl + cl * height
            jac_sign[i] = -1.0
        else:
            jac_dest[i] = offsets["D" if is_u[c] else "C"][k] + rl + cl * ng[k]
    # hpipm's dynamics are x_(k+1) = A x_k + B u_k + b: the gap rows must be x_(k+1) - step(x_k, u_k), +I
    values = np.array(functions[0](np.zeros(nw), np.zeros(int(pb.nlp["p"].numel())))[3].nonzeros())
    diagonal = [i for i in identity if row_local[jrow[i]] == local[jcol[i]]]
    if (len(diagonal) != len(identity) or len(identity) != sum(nx[1:])
            or not np.all(values[identity] == 1.0)):
        raise ValueError("the gap rows are not x_(k+1) - step(x_k, u_k)")
    hess_sp = functions[1].sparsity_out(0)
    hrow, hcol = np.array(hess_sp.get_triplet()[0]), np.array(hess_sp.get_triplet()[1])
    if not hess_sp.is_symmetric():
        raise ValueError("the Gauss-Newton Hessian's sparsity is not symmetric")
    hess_dest = np.full(len(hrow), -1)
    for i, (r, c) in enumerate(zip(hrow, hcol, strict=True)):
        k = stage_of[r]
        if stage_of[c] != k:
            raise ValueError(f"the Hessian couples variable {r} (stage {k}) and {c} (stage {stage_of[c]})")
        rl, cl = local[r], local[c]
        if is_u[r] and is_u[c]:
            hess_dest[i] = offsets["R"][k] + rl + cl * nu[k]
        elif is_u[r]:
            hess_dest[i] = offsets["S"][k] + rl + cl * nu[k]
        elif not is_u[c]:
            hess_dest[i] = offsets["Q"][k] + rl + cl * nx[k]
        # x-row, u-column: the transpose of S, which hpipm takes once
    # boxes: the finite bounds of each stage's controls then states (hpipm's order)
    lbw, ubw = np.asarray(pb.lbw, dtype=float), np.asarray(pb.ubw, dtype=float)
    bounded = np.isfinite(lbw) | np.isfinite(ubw)
    idxbx, idxbu, nbx, nbu, box_w = [], [], [], [], []
    for k in range(n + 1):
        bu = [i for i in range(uo[k], uo[k] + nu[k]) if bounded[i]]
        bx = [i for i in range(xo[k], xo[k] + nx[k]) if bounded[i]]
        idxbu += [i - uo[k] for i in bu]
        idxbx += [i - xo[k] for i in bx]
        nbu.append(len(bu))
        nbx.append(len(bx))
        box_w += bu + bx
    con_rows = np.concatenate([np.arange(co[k], co[k] + ng[k]) for k in range(n + 1)])
    lbg, ubg = np.asarray(pb.lbg, dtype=float), np.asarray(pb.ubg, dtype=float)
    ints = {"nx": nx, "nu": nu, "nbx": nbx, "nbu": nbu, "ng": ng, "xo": xo, "uo": uo, "go": go + [0], "co": co,
            "box_w": box_w, "idxbx": idxbx or [0], "idxbu": idxbu or [0], "con_rows": con_rows,
            "jac_col": jcol, "jac_row": jrow, "jac_dest": jac_dest, "hess_dest": hess_dest,
            **{f"{name}_off": offsets[name] for name in "ABQSRCD"}, "nblk": [size]}
    doubles = {"box_lb_mask": np.isfinite(lbw[box_w]), "box_ub_mask": np.isfinite(ubw[box_w]),
               "con_lb_mask": np.isfinite(lbg[con_rows]), "con_ub_mask": np.isfinite(ubg[con_rows]),
               "jac_sign": jac_sign}
    return {**{k: np.asarray(v, dtype=np.int32) for k, v in ints.items()},
            **{k: np.asarray(v, dtype=np.float64) for k, v in doubles.items()}}


class NativeSqp:
    """The compiled SQP of one :class:`agents.ocp.StagedProblem`.

    Raises:
        NativeSqpUnavailable: no library (no compiler, or casadi without hpipm).
        ValueError: the problem is not stage-wise as hpipm needs it (a Jacobian or Hessian entry across stages).
    """

    def __init__(self, pb, tol_pr: float, tol_du: float, hpipm_choice: HpipmChoice = "auto",  # noqa: ANN001
                 qp_warm_start: bool = True) -> None:
        """``hpipm_choice``: ``ocp.solver.hpipm`` (:func:`agents.hpipm.select`); ``qp_warm_start``:
        ``ocp.solver.qp_warm_start`` (:data:`QP_WARM_START_BELOW`)."""
        self.tol_pr, self.tol_du = tol_pr, tol_du
        self.build, why = hpipm.select(hpipm_choice)
        log.debug("sqp-native on the %s hpipm (%s)", self.build.name, why)
        self._keep: list[np.ndarray] = []
        try:
            self._load(pb)
        except NativeSqpUnavailable as exc:
            if self.build.name == "wheel":
                raise
            # e.g. a libc without dlmopen, or a broken install: the same SQP on casadi's hpipm, not sqp-hpipm
            log.warning("sqp-native cannot link the %s hpipm (%s); linking casadi's wheel's", self.build.name, exc)
            self.build = hpipm.wheel_build()
            self._load(pb)
        # hpipm in speed mode with casadi's residual tolerances of sqp-hpipm (agents.solvers.solver_options)
        self._handle = self._new(ctypes.byref(self._problem), 1, 50, 1e-5, 1e-6, 1e-5, 1e-5,
                                 QP_WARM_START_BELOW if qp_warm_start else 0.0)
        if not self._handle:
            raise NativeSqpUnavailable("sqp_new failed")
        nw, nr = len(pb.lbw), len(pb.lbg)
        self._w, self._lam_x, self._lam_g = np.zeros(nw), np.zeros(nw), np.zeros(nr)
        self._g, self._p = np.zeros(nr), np.zeros(int(pb.nlp["p"].numel()))
        self._info = np.zeros(5, dtype=np.int32)

    def _load(self, pb) -> None:  # noqa: ANN001
        lib, layout = _library(pb, _key(pb, self.build), self.build)
        self._problem = self._struct(pb, layout)
        try:
            self._lib = Library(lib, self.build.isolated)
            self._new = self._lib.function("sqp_new", ctypes.c_void_p,
                                           [ctypes.POINTER(_Problem), _I, _I, _D, _D, _D, _D, _D])
            self._solve = self._lib.function("sqp_solve", _I,
                                             [ctypes.c_void_p, _PD, _PD, _PD, _PD, _I, _I, _D, _D, _D, _PD, _PI])
            self._free = self._lib.function("sqp_free", None, [ctypes.c_void_p])
        except OSError as exc:
            raise NativeSqpUnavailable(str(exc)) from None

    def __del__(self) -> None:
        handle = getattr(self, "_handle", None)
        if handle:
            self._free(handle)
            self._handle = None

    def _pointer(self, values: np.ndarray, dtype: type, ctype: type):  # noqa: ANN202
        arr = np.ascontiguousarray(values, dtype=dtype)
        self._keep.append(arr)  # the C side keeps the pointer: the array lives as long as the solver
        return arr.ctypes.data_as(ctype)

    def _struct(self, pb, layout: dict[str, np.ndarray]) -> _Problem:  # noqa: ANN001
        pr = _Problem()
        pr.N, pr.nw, pr.ng_rows, pr.np = pb.n, len(pb.lbw), len(pb.lbg), int(pb.nlp["p"].numel())
        for name, arr in layout.items():
            if name != "nblk":
                setattr(pr, name, self._pointer(arr, np.int32 if arr.dtype == np.int32 else np.float64,
                                                _PI if arr.dtype == np.int32 else _PD))
        for name in ("lbw", "ubw", "lbg", "ubg"):
            setattr(pr, name, self._pointer(getattr(pb, name), np.float64, _PD))
        pr.nbox, pr.ncon = len(layout["box_w"]), len(layout["con_rows"])
        pr.jac_nnz, pr.hess_nnz = len(layout["jac_col"]), len(layout["hess_dest"])
        pr.nblk = int(layout["nblk"][0])
        return pr

    def solve(self, w0: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None, max_iter: int,
              line_search_trials: int, deadline: float = float("inf")) -> NativeResult:
        """One SQP solve from ``w0`` (``lam``: the previous solve's multipliers, else zero); ``line_search_trials``
        0 takes every step whole; ``deadline`` (``time.perf_counter()`` s) stops it after the iteration past it."""
        self._w[:] = w0
        self._p[:] = p
        if lam is None:
            self._lam_x.fill(0.0)
            self._lam_g.fill(0.0)
        else:
            self._lam_x[:], self._lam_g[:] = lam
        pd = _PD
        code = self._solve(self._handle, self._w.ctypes.data_as(pd), self._p.ctypes.data_as(pd),
                           self._lam_x.ctypes.data_as(pd), self._lam_g.ctypes.data_as(pd), max_iter,
                           line_search_trials, self.tol_pr, self.tol_du, deadline, self._g.ctypes.data_as(pd),
                           self._info.ctypes.data_as(_PI))
        status = STATUS.get(code, f"status {code}")
        if code == 4:
            status = f"QP_Failed (hpipm status {int(self._info[2])})"
        info = self._info
        return NativeResult(self._w.copy(), self._lam_x.copy(), self._lam_g.copy(), self._g.copy(), status,
                            int(info[0]), int(info[1]), int(info[3]), int(info[4]))
