"""Spherical visual predictive controller (paper section IV.B, eqs. 26-31).

The optimal control problem (26)-(31) is transcribed by single shooting: the decision variables are
the N controls ``u_0..u_{N-1}`` (20 numbers for N = 10) plus four non-negative slacks, one per
bounded state (``z_dot``, ``psi``, ``omega``, ``sigma``), shared over the horizon. The predicted
states are the explicit roll-out of :func:`~spiral_avoid.core.vpc_model.vpc_step` from the current
state, so the dynamics never appear as constraints. Control bounds (30) are hard simple bounds.
State bounds (29) and (31) are imposed on the predicted states k = 1..N as *soft* constraints,
``lb - s <= x_k <= ub + s`` with an exact L1 penalty ``1e4 * s`` (plus ``1e2 * s^2`` for
curvature): whenever the hard-constrained problem is feasible the slacks are zero and the bounds
hold exactly, but a current state that is already outside its bounds (or ``sigma_1``, which no
control can move) never makes the problem infeasible. Only ``sigma`` of (29) is bounded; the
``gamma`` bound [-pi, pi] is meaningless with a wrapped azimuth. The heading bound applies to the
unwrapped predicted heading ``psi_0 + T_s sum Omega``: callers pass headings wrapped to [-pi, pi], so
the |psi| <= 2 pi bound cannot bind within a horizon of a few seconds. The *reported* cost
:attr:`VPCResult.cost` is the paper's J_s* of (27)-(28) at the returned plan, without any slack
term.

Solver choice. Measured on the 2-core Xeon development VM with ``python -m spiral_avoid.bench.vpc
--steps 1000`` (closed loop on the model, IPOPT solving at the same states in the same run): the
VPC takes a median of 0.16-0.19 ms and a p99 of 0.30-0.42 ms per warm-started step, timed around
``step()`` on an otherwise idle machine, against 6.7-7.3 ms median for CasADi + IPOPT on the
identical NLP (exact Hessian, tol 1e-12), i.e. about 40x faster, with J_s* within 1e-5 relative of
IPOPT's at every step. The solver
is CasADi's ``sqpmethod`` with a Gauss-Newton Hessian given as ``hess_lag`` (the cost is a sum of
squares, so ``2 J'J`` is positive semi-definite, needs only the residual Jacobian and converges in
1-2 iterations from the shifted plan, 1.26 on average) and qpOASES as QP solver (online active set,
hot-started from the previous working set: the SQP + active-set strategy the paper ran in ACADO).
Measured and rejected: the exact, regularised Hessian (indefinite; did not reach the tolerance in 10
iterations, ~1 ms); qrqp (hundreds of ms, wrong active sets); OSQP and ProxQP (15-70 ms, inaccurate);
DAQP (similar median, frequent non-convergence); HPIPM (rejects the single-shooting structure).
Python overhead came next: a CasADi call with numpy or dict arguments spends ~100 us converting
them, so the solver is bound once to preallocated numpy arrays through ``casadi.FunctionBuffer`` and
a step only writes the 7 parameters and the shifted warm start. Last, the four oracle functions
(f and g, their derivatives, the Gauss-Newton Hessian, the gradient) are emitted as C, compiled
with the system gcc at -O2 (about 1.5 s, once: the shared object is cached in :func:`cache_dir`
under a hash of its source) and loaded with ``casadi.external``, which cut the median from 0.14 to
0.09 ms with the VPC running alone (0.20 to 0.17 ms interleaved with IPOPT, which evicts the VPC
from the CPU caches, as other work will between two 40 Hz steps). Without a compiler, or if a
compiled function disagrees with the interpreted one, the interpreted path is used (``jit_error``
says why), still well inside the 1 ms target.

``reset()`` rebuilds the solver instance from the kept oracle functions (about 1 ms) because
qpOASES's hot-start working set otherwise survives it and changes the last bits of later solutions:
a reset controller repeats a fresh controller's run bit for bit, which the Monte Carlo campaign's
reproducibility relies on.

Solver output never reaches stdout. qpOASES prints a licence banner whenever a QP instance is
created and error traces when a QP goes wrong (741 lines in one probe of degenerate states), whatever
its ``printLevel``; CasADi routes both through Python's ``sys.stdout``. Every solver build, reset and
solve therefore runs with ``sys.stdout`` replaced by a guard (:func:`_quiet_stdout`) that drops what
the threads inside a solver call write (counted in :attr:`SphericalVPC.solver_messages`, the last
line kept in :attr:`SphericalVPC.last_solver_message`) and passes every other thread's output
through. One :class:`SphericalVPC` is not safe to step from two threads at once.

Degenerate solves. A solver can report success on a problem the model does not describe (a yaw
rate of 1e6 rad/s "solved" with a slack of 8.5e5 on the yaw-rate bound) or return a plan that no
admissible plan could be. ``step`` reports these as fallbacks with ``status`` :data:`DEGENERATE_STATUS`
and a reason, by cheap scalar tests on what it computes anyway:

- before solving, the current state is outside the model's envelope: ``|z_dot|``, ``|psi|`` or
  ``|omega|`` beyond :data:`ENVELOPE_FACTOR` times its bound of (29)/(31) (10 m/s, 20 pi rad,
  100 deg/s at the defaults). Such a state is not flown by any plan the QP can describe, and solving
  it leaves qpOASES's working set unusable for the next steps; it is never passed to the solver;
- after solving, a state-bound slack above :data:`DEGENERATE_SLACK_FACTOR` times its bound (pi for
  sigma): the plan leaves the bounds by more than any state in the envelope can;
- after solving, J_s* outside ``[e_0' Q e_0, J_max]``: below the cost the current feature error alone
  contributes (no control changes the k = 0 term), or above ``J_max = pi^2 (N (q_1 + q_2) + p_1 +
  p_2) + N (r_1 F_max^2 + r_2 Omega_max^2)``, the cost of the worst admissible plan (wrapped errors are
  at most pi).

A degenerate solve rebuilds the solver instance as ``reset`` does (about 1 ms), so that a poisoned
QP working set cannot carry into the next steps. The normal path's arithmetic is unchanged.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from math import atan2, cos, sin
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.numeric import all_finite
from spiral_avoid.core.vpc_model import NU, NX, VPCConfig, feature_error, vpc_step

SOLVERS = ("sqp", "ipopt")
"""Solver names accepted by :class:`SphericalVPC`: the fast default and the IPOPT reference."""

SLACK_L1_WEIGHT = 1e4
"""Exact-penalty weight on the state-bound slacks (per unit of violation)."""
SLACK_L2_WEIGHT = 1e2
"""Quadratic weight on the slacks (keeps the QP Hessian positive definite)."""
SQP_TOLERANCE = 1e-8
"""Primal and dual (Lagrangian gradient) tolerance of the SQP."""
IPOPT_TOLERANCE = 1e-12
"""IPOPT tolerance: at the default 1e-8 its barrier leaves ~2% error on the tiny (~4e-6) cost near
the reference, which is useless as a cost reference; 1e-12 costs ~10% more time."""
N_SLACK = 4  # z_dot, psi, omega, sigma
POLE_TOLERANCE = 1e-6
"""|sin(sigma)| below which the current state is rejected (eq. 25 divides by sin(sigma))."""
USABLE_STATUSES = frozenset(
    {
        "Solve_Succeeded",
        "Solved_To_Acceptable_Level",
        "Maximum_Iterations_Exceeded",
        "Search_Direction_Becomes_Too_Small",
    }
)
"""Solver statuses whose (finite) iterate is used even when the solver does not report success: the
control bounds are simple bounds that every SQP/IPOPT iterate satisfies and the state bounds are
soft, so any finite iterate is an admissible plan. "Search_Direction_Becomes_Too_Small" is what the
SQP reports at the solution when the active slack penalties keep the dual residual above 1e-8."""
ORACLES = ("nlp_fg", "nlp_jac_fg", "nlp_hess_l", "nlp_grad")
"""The sqpmethod oracle functions that the JIT path compiles."""
JIT_CFLAGS = ("-O2", "-fPIC", "-shared")
JIT_COMPILE_TIMEOUT_S = 120.0
CACHE_ENV = "SPIRAL_AVOID_CACHE_DIR"
"""Environment variable overriding the directory of compiled VPC oracles."""
DEGENERATE_STATUS = "degenerate"
"""``SolveStats.status`` of a fallback for a degenerate solve (see the module doc)."""
ENVELOPE_FACTOR = 10.0
"""A current ``|z_dot|``, ``|psi|`` or ``|omega|`` beyond this many times its bound is outside the model's envelope."""
DEGENERATE_SLACK_FACTOR = 2.0 * ENVELOPE_FACTOR
"""A state-bound slack beyond this many times its bound (pi for sigma) makes a solve degenerate; twice
the envelope, so that a state at the envelope's edge plus a horizon of drift never trips it."""
COST_RTOL = 1e-9
"""Relative tolerance of the cost-range test (the k = 0 term is computed twice, by CasADi and here)."""

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SolveStats:
    """Statistics of one solve: wall time of the whole ``step`` (s), SQP/IPOPT iterations, the
    solver's return status and whether it reported convergence."""

    wall_time_s: float
    iterations: int
    status: str
    success: bool


@dataclass(frozen=True)
class VPCResult:
    """One VPC step.

    ``u`` is [F (N), Omega (rad/s)], always finite and inside the control bounds. ``cost`` is J_s*
    of eqs. (27)-(28) (with the R u'u term, without slack penalties) of the returned plan, NaN when
    ``fallback`` is set. ``predicted_states`` is (N+1, 5), row 0 the current state, gamma wrapped to
    [-pi, pi], psi not wrapped; ``predicted_controls`` is (N, 2). ``fallback`` is True when ``u``
    does not come from a solution of this step (bad input, solver failure, a degenerate solve with
    ``stats.status`` :data:`DEGENERATE_STATUS`); ``reason`` then says why
    ("" otherwise), ``u`` is the previous plan's next control (else hover thrust m g clamped to the
    thrust bounds, Omega = 0), the predictions are the roll-out of the fallback controls (NaN when
    the state itself is unusable; at a pole, from sigma moved ``POLE_TOLERANCE`` off it, row 0 still
    the measured state).
    """

    u: FloatArray
    cost: float
    predicted_states: FloatArray
    predicted_controls: FloatArray
    stats: SolveStats
    fallback: bool
    reason: str


class _StdoutGuard(io.TextIOBase):
    """``sys.stdout`` while solver code runs: the writes of the threads inside a solver call are kept
    (to be dropped by the caller), every other thread's go to the real stdout (``None``: nowhere)."""

    def __init__(self) -> None:
        super().__init__()
        self.real: Any = None
        self.depth: dict[int, int] = {}
        """Thread id -> nesting depth of its :func:`_mute` calls."""
        self.kept: dict[int, list[str]] = {}
        """Thread id -> what it wrote while muted (created on its first write)."""

    def write(self, text: str) -> int:
        tid = threading.get_ident()
        if tid in self.depth:
            kept = self.kept.setdefault(tid, [])
            if len(kept) < 100:  # a bounded record; the rest is dropped unseen
                kept.append(text)
            return len(text)
        real = self.real
        return int(real.write(text)) if real is not None else len(text)

    def flush(self) -> None:
        real = self.real
        if real is not None:
            real.flush()

    def writable(self) -> bool:
        return True

    def __getattr__(self, name: str) -> Any:  # encoding, isatty, fileno ... of the real stream
        return getattr(self.real, name)


_GUARD = _StdoutGuard()
_guard_lock = threading.Lock()
_NOTHING: list[str] = []


def _mute() -> None:
    """Start keeping what this thread writes to ``sys.stdout`` away from it (nests; pair with :func:`_unmute`)."""
    tid = threading.get_ident()
    g = _GUARD
    with _guard_lock:
        if sys.stdout is not g:  # first user (or someone replaced it meanwhile): install over the current one
            g.real = sys.stdout
            sys.stdout = g
        depth = g.depth
        depth[tid] = depth.get(tid, 0) + 1


def _unmute() -> list[str]:
    """End one :func:`_mute` of this thread; the outermost returns what the thread wrote meanwhile
    (an empty list, not to be modified, when nothing)."""
    tid = threading.get_ident()
    g = _GUARD
    with _guard_lock:
        depth = g.depth
        d = depth.pop(tid, 0)
        if d > 1:
            depth[tid] = d - 1
            return _NOTHING
        kept = g.kept.pop(tid, _NOTHING) if g.kept else _NOTHING
        if not depth and sys.stdout is g:  # the last user restores the real stream
            sys.stdout = g.real
            g.real = None
        return kept


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[list[str]]:
    """Drop what this thread prints through ``sys.stdout`` (CasADi's route for qpOASES) for the
    duration; other threads' output passes. Yields the list that receives the dropped text."""
    out: list[str] = []
    _mute()
    try:
        yield out
    finally:
        out.extend(_unmute())


def cache_dir() -> Path:
    """Directory of compiled VPC oracles: ``$SPIRAL_AVOID_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/spiral_avoid``, else ``~/.cache/spiral_avoid``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "spiral_avoid"


def _compile_oracles(solver: Any) -> tuple[dict[str, Any] | None, str]:
    """C code of the solver's oracle functions, compiled once per content into :func:`cache_dir`.

    Returns ``(functions by name, "")`` or ``(None, why not)``. The shared object is named by the
    SHA-256 of the generated source, the CasADi version and the flags, written to a temporary file
    and renamed into place (safe with concurrent processes), and every loaded function is checked
    against the interpreted one before use.
    """
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        return None, f"no C compiler ({cc!r} not found)"
    fns = {name: solver.get_function(name) for name in ORACLES}
    cg = ca.CodeGenerator("spiral_avoid_vpc.c", {"with_header": False})
    for fn in fns.values():
        cg.add(fn)
    source = cg.dump()
    key = hashlib.sha256("\n".join([ca.CasadiMeta.version(), cc, *JIT_CFLAGS, source]).encode()).hexdigest()[:20]
    try:
        folder = cache_dir()
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK):
            raise PermissionError(f"{folder} is not writable")
    except (OSError, RuntimeError):  # no home, read-only cache: a per-user temporary directory
        folder = Path(tempfile.gettempdir()) / f"spiral_avoid-{os.getuid()}"
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = folder.stat()
    except OSError as exc:
        return None, f"no usable cache directory for the compiled VPC oracles: {exc}"
    if st.st_uid != os.getuid() or st.st_mode & 0o022:  # never load code others could have written
        return None, f"cache directory {folder} is not private to this user"
    lib = folder / f"vpc_oracles_{key}.so"
    if not lib.is_file():
        try:
            with tempfile.TemporaryDirectory(prefix="spiral_avoid_vpc_") as tmp:
                src = Path(tmp) / "spiral_avoid_vpc.c"
                src.write_text(source)
                out = Path(tmp) / "oracles.so"
                proc = subprocess.run(
                    [cc, *JIT_CFLAGS, "-o", str(out), str(src), "-lm"],
                    capture_output=True,
                    text=True,
                    timeout=JIT_COMPILE_TIMEOUT_S,
                    check=False,
                )
                if proc.returncode != 0 or not out.is_file():
                    return None, f"{cc} failed: {proc.stderr.strip()[:300]}"
                fd, staged = tempfile.mkstemp(dir=folder, prefix=f".{lib.name}.", suffix=".tmp")
                os.close(fd)
                shutil.copyfile(out, staged)
                os.replace(staged, lib)  # atomic: concurrent builders never see a partial file
        except (OSError, subprocess.SubprocessError) as exc:
            return None, f"cannot compile the VPC oracles into {folder}: {exc}"
    try:
        ext = {name: ca.external(name, str(lib)) for name in ORACLES}
    except Exception as exc:
        return None, f"cannot load {lib}: {exc}"
    rng = np.random.default_rng(0)
    for name, fn in fns.items():
        args = [rng.uniform(0.5, 1.5, fn.nnz_in(i)) for i in range(fn.n_in())]
        ref = fn.call([ca.DM(fn.sparsity_in(i), a) for i, a in enumerate(args)])
        got = ext[name].call([ca.DM(fn.sparsity_in(i), a) for i, a in enumerate(args)])
        for r, g in zip(ref, got, strict=True):
            r_nz, g_nz = np.array(r.nonzeros()), np.array(g.nonzeros())
            if r_nz.shape != g_nz.shape or not np.allclose(r_nz, g_nz, rtol=1e-9, atol=1e-12):
                return None, f"compiled {name} in {lib} disagrees with the interpreted function"
    return ext, ""


@dataclass(frozen=True)
class _Problem:
    """The symbolic NLP and its constant bounds."""

    w: Any
    p: Any
    f: Any
    g: Any
    hess_gn: Any
    lbw: FloatArray
    ubw: FloatArray
    lbg: FloatArray
    ubg: FloatArray
    predict: Any  # Function (U, p) -> (X (5 x N+1), J_paper)


def _build_problem(cfg: VPCConfig) -> _Problem:
    N = cfg.horizon
    U = ca.SX.sym("U", NU * N)
    S = ca.SX.sym("S", N_SLACK)
    P = ca.SX.sym("P", NX + 2)
    x = P[:NX]
    s_ref = P[NX:]
    sq_q = ca.sqrt(ca.DM(cfg.q_weights))
    sq_r = ca.sqrt(ca.DM(cfg.r_weights))
    sq_p = ca.sqrt(ca.DM(cfg.p_weights))
    residuals = []
    bounded = []
    states = [x]
    for k in range(N):
        u = U[NU * k : NU * (k + 1)]
        residuals += [sq_q * feature_error(x[3:5], s_ref), sq_r * u]
        x = vpc_step(x, u, cfg, wrap_gamma=False)
        states.append(x)
        bounded.append(x[0:4])  # z_dot, psi, omega, sigma of x_{k+1}
    residuals.append(sq_p * feature_error(x[3:5], s_ref))
    res = ca.vertcat(*residuals)
    j_paper = ca.sumsqr(res)
    H = ca.horzcat(*bounded)  # 4 x N
    S_rep = ca.repmat(S, 1, N)
    g = ca.vertcat(ca.vec(H - S_rep), ca.vec(H + S_rep))
    w = ca.vertcat(U, S)
    f = j_paper + SLACK_L1_WEIGHT * ca.sum1(S) + SLACK_L2_WEIGHT * ca.sumsqr(S)
    # Gauss-Newton Hessian of the Lagrangian (constraints' curvature ignored), full symmetric.
    Jr = ca.jacobian(res, w)
    slack_h = ca.diag(ca.vertcat(ca.DM.zeros(NU * N), ca.DM.ones(N_SLACK) * 2.0 * SLACK_L2_WEIGHT))
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", g.shape[0])
    hess_gn = ca.Function(
        "nlp_hess_l",
        [w, P, lam_f, lam_g],
        [lam_f * (2.0 * (Jr.T @ Jr) + slack_h)],
        ["x", "p", "lam_f", "lam_g"],
        ["hess_gamma_x_x"],
    )
    ub = np.array(
        [cfg.vertical_speed_max_mps, cfg.heading_max_rad, cfg.yaw_rate_max_radps, cfg.sigma_max_rad]
    )
    lb = np.array(
        [-cfg.vertical_speed_max_mps, -cfg.heading_max_rad, -cfg.yaw_rate_max_radps, cfg.sigma_min_rad]
    )
    lbg = np.concatenate([np.full(N_SLACK * N, -np.inf), np.tile(lb, N)])
    ubg = np.concatenate([np.tile(ub, N), np.full(N_SLACK * N, np.inf)])
    u_lo = [cfg.thrust_min_n, -cfg.yaw_rate_cmd_max_radps]
    u_hi = [cfg.thrust_max_n, cfg.yaw_rate_cmd_max_radps]
    lbw = np.concatenate([np.tile(u_lo, N), np.zeros(N_SLACK)])
    ubw = np.concatenate([np.tile(u_hi, N), np.full(N_SLACK, np.inf)])
    predict = ca.Function("vpc_predict", [U, P], [ca.horzcat(*states), j_paper], ["U", "p"], ["X", "J"])
    return _Problem(w, P, f, g, hess_gn, lbw, ubw, lbg, ubg, predict)


class _Bound:
    """A CasADi Function bound once to preallocated numpy arrays (``casadi.FunctionBuffer``)."""

    def __init__(self, fn: Any, inputs: dict[str, FloatArray]) -> None:
        self.fn = fn
        self.inputs = inputs
        self.outputs: dict[str, FloatArray] = {}
        self.buffer, self.evaluate = fn.buffer()
        for i, name in enumerate(fn.name_in()):
            arr = inputs.setdefault(name, np.zeros(fn.nnz_in(i)))
            self.buffer.set_arg(i, arr.data)
        for i, name in enumerate(fn.name_out()):
            out = np.zeros(fn.nnz_out(i))
            self.outputs[name] = out
            self.buffer.set_res(i, out.data)

    def __call__(self) -> int:
        self.evaluate()
        return int(self.buffer.ret())


def _shift_blocks(src: FloatArray, dst: FloatArray, n_blocks: int, block: int, start: int = 0) -> None:
    """Copy ``n_blocks`` blocks of ``block`` entries of ``src[start:]`` into ``dst[start:]`` shifted
    left by one block, the last block repeated (a warm start one period later). Three slice copies:
    the same values as an index gather, at a fraction of its cost in a 40 Hz loop."""
    end = start + n_blocks * block
    dst[start : end - block] = src[start + block : end]
    dst[end - block : end] = src[end - block : end]


class SphericalVPC:
    """Spherical visual predictive controller: ``step(x, s_ref)`` -> optimal ``u`` and J_s*.

    ``solver="sqp"`` (default) is the fast Gauss-Newton SQP with qpOASES; ``solver="ipopt"`` solves
    the identical NLP with CasADi + IPOPT (reference for the benchmark). The solver is built once
    here; a bad configuration raises :class:`ParameterError`. ``step`` never raises on run-time
    data: on non-finite input or a failed solve it returns a bounded fallback control.
    """

    def __init__(self, cfg: VPCConfig, *, solver: str = "sqp", jit: bool = True) -> None:
        if not isinstance(cfg, VPCConfig):
            raise ParameterError(f"vpc_controller: expected a VPCConfig, got {type(cfg).__name__}")
        if solver not in SOLVERS:
            raise ParameterError(f"vpc_controller: unknown solver {solver!r} (known: {', '.join(SOLVERS)})")
        self.cfg = cfg
        self.solver_name = solver
        N = cfg.horizon
        self._N = N
        prob = _build_problem(cfg)
        self._lbw = prob.lbw
        self._ubw = prob.ubw
        self._u_lo = prob.lbw[:NU].copy()
        self._u_hi = prob.ubw[:NU].copy()
        self._hover = np.array([cfg.hover_thrust_n, 0.0])
        self._prob = prob
        # Degenerate-solve limits (module doc): plain floats, compared with scalars in step().
        f = ENVELOPE_FACTOR
        self._envelope = (f * cfg.vertical_speed_max_mps, f * cfg.heading_max_rad, f * cfg.yaw_rate_max_radps)
        fs = DEGENERATE_SLACK_FACTOR
        self._slack_limit = (
            fs * cfg.vertical_speed_max_mps, fs * cfg.heading_max_rad, fs * cfg.yaw_rate_max_radps, math.pi
        )
        q, r, pw = cfg.q_weights, cfg.r_weights, cfg.p_weights
        self._q = (float(q[0]), float(q[1]))
        f_max = max(abs(cfg.thrust_min_n), abs(cfg.thrust_max_n))
        self._cost_max = (math.pi**2 * (N * (q[0] + q[1]) + pw[0] + pw[1])
                          + N * (r[0] * f_max**2 + r[1] * cfg.yaw_rate_cmd_max_radps**2)) * (1.0 + COST_RTOL)
        self.solver_messages = 0
        """Lines the solver tried to print (dropped, never on stdout) since construction."""
        self.last_solver_message = ""
        """The last of them, stripped (e.g. a qpOASES error trace line)."""
        self._nlp = {"x": prob.w, "p": prob.p, "f": prob.f, "g": prob.g}
        self.jit = False
        self.jit_error = "not requested" if not jit else ""  # why the compiled path is not used
        self._oracles: dict[str, Any] | None = None
        with _quiet_stdout():
            first = self._make_solver(solver, self._nlp, prob)
            if solver == "sqp":
                # The oracle functions are kept so that reset() can rebuild the solver in ~1 ms.
                self._oracles = {name: first.get_function(name) for name in ORACLES}
                if jit:
                    ext, self.jit_error = _compile_oracles(first)
                    if ext is not None:
                        try:
                            self._make_solver(solver, self._nlp, prob, oracles=ext)
                            self._oracles, self.jit = ext, True
                        except Exception as exc:
                            self.jit_error = f"solver with compiled oracles failed to build: {exc}"
            elif jit:
                self.jit_error = "the IPOPT reference is always interpreted"
        self._nlpsol = first
        self._inputs: dict[str, FloatArray] = {
            "x0": np.zeros(prob.lbw.size),
            "p": np.zeros(NX + 2),
            "lbx": prob.lbw.copy(),
            "ubx": prob.ubw.copy(),
            "lbg": prob.lbg.copy(),
            "ubg": prob.ubg.copy(),
            "lam_x0": np.zeros(prob.lbw.size),
            "lam_g0": np.zeros(prob.lbg.size),
        }
        if self._oracles is None:  # IPOPT: no state across calls but what step() passes in
            with _quiet_stdout():
                self._sol = _Bound(first, self._inputs)
        self._used = True
        self._fresh_solver()
        self._pred = _Bound(prob.predict, {"p": self._inputs["p"]})
        self._u_lo_all = prob.lbw[: NU * N].copy()
        self._u_hi_all = prob.ubw[: NU * N].copy()
        self._plan: FloatArray | None = None
        self._plan_age = 0
        self.reset()

    def _fresh_solver(self) -> None:
        """A new solver instance bound to the input arrays: no QP working set from earlier solves.

        qpOASES hot-starts every QP from the previous working set, state that ``reset`` must also
        forget for a reset controller to repeat a run bit for bit.
        """
        if self._oracles is not None:
            with _quiet_stdout():  # a new QP memory prints the qpOASES banner
                self._nlpsol = self._make_solver(self.solver_name, self._nlp, self._prob, oracles=self._oracles)
                self._sol = _Bound(self._nlpsol, self._inputs)
        self._used = False

    def _make_solver(
        self, solver: str, nlp: dict[str, Any], prob: _Problem, *, oracles: dict[str, Any] | None = None
    ) -> Any:
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        if solver == "ipopt":
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "tol": IPOPT_TOLERANCE, "max_iter": 500}
            return ca.nlpsol("vpc_ipopt", "ipopt", nlp, opts)
        opts.update(
            {
                "qpsol": "qpoases",
                "qpsol_options": {"printLevel": "none", "error_on_fail": False},
                "hess_lag": prob.hess_gn if oracles is None else oracles["nlp_hess_l"],
                "max_iter": self.cfg.max_sqp_iterations,
                "tol_pr": SQP_TOLERANCE,
                "tol_du": SQP_TOLERANCE,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "calc_lam_p": False,
            }
        )
        if oracles is not None:
            opts["cache"] = dict(oracles)
        return ca.nlpsol("vpc_sqp", "sqpmethod", nlp, opts)

    @property
    def horizon(self) -> int:
        """N, prediction horizon, steps."""
        return self._N

    def reset(self) -> None:
        """Forget the warm start, the QP working set and the previous plan: the next step starts
        from hover (Omega = 0) exactly as after construction."""
        if self._used:
            self._fresh_solver()
        self._cold_start()
        self._plan = None
        self._plan_age = 0

    def _cold_start(self) -> None:
        ins = self._inputs
        ins["x0"][:] = np.concatenate([np.tile(self._hover, self._N), np.zeros(N_SLACK)])
        ins["lam_x0"][:] = 0.0
        ins["lam_g0"][:] = 0.0

    # -- run time ---------------------------------------------------------------------------------

    def step(self, x: ArrayLike, s_ref: tuple[float, float] | Sequence[float] | ArrayLike) -> VPCResult:  # noqa: PLR0915 (over the size limits: to be split)
        """One control period: optimal ``u`` for state ``x`` and reference features ``s_ref``.

        ``x`` is [z_dot (m/s, down +), psi (rad), omega (rad/s), sigma (rad), gamma (rad)],
        ``s_ref`` is [sigma*, gamma*] (rad). Warm-started from the previous plan shifted by one
        step. Never raises; see :class:`VPCResult` for the fallback behaviour.
        """
        t0 = time.perf_counter()
        try:
            xa = np.array(x, dtype=float).reshape(-1)
            sr = np.array(s_ref, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            return self._fallback(t0, None, f"input is not numeric ({exc})")
        if xa.shape != (NX,) or sr.shape != (2,):
            return self._fallback(
                t0, None, f"expected x with {NX} and s_ref with 2 components, got {xa.size} and {sr.size}"
            )
        xl = xa.tolist()
        srl = sr.tolist()
        if not all(map(math.isfinite, xl + srl)):
            return self._fallback(t0, xa if all(map(math.isfinite, xl)) else None, "non-finite state or reference")
        if abs(math.sin(xl[3])) < POLE_TOLERANCE:
            return self._fallback(t0, xa, "sigma at a pole: eq. (25) is undefined", status="invalid_input")
        env = self._envelope
        if abs(xl[0]) > env[0] or abs(xl[1]) > env[1] or abs(xl[2]) > env[2]:
            return self._fallback(t0, xa, self._envelope_reason(xl), status=DEGENERATE_STATUS)
        if abs(xl[4]) > math.pi:
            xa[4] = math.atan2(math.sin(xl[4]), math.cos(xl[4]))
        p = self._inputs["p"]
        p[:NX] = xa
        p[NX:] = sr
        self._used = True
        _mute()  # qpOASES prints its error traces through sys.stdout
        try:
            ret = self._sol()
        except Exception as exc:
            return self._fail(t0, xa, f"solver raised: {exc}")
        finally:
            printed = _unmute()
            if printed:
                self._note_output(printed)
        if ret != 0:
            return self._fail(
                t0, xa, f"solver evaluation failed (code {ret}): NaN/inf in the model, e.g. sigma at a pole"
            )
        out = self._sol.outputs
        w = out["x"]
        if not all_finite(w):
            return self._fail(t0, xa, "solver returned a non-finite solution")
        st = self._sol.buffer.stats()
        status = str(st.get("return_status", ""))
        success = bool(st.get("success", False))
        iterations = int(st.get("iter_count", -1))
        if not success and status not in USABLE_STATUSES:
            return self._fail(t0, xa, f"solver failed: {status}", iterations=iterations, status=status)
        N = self._N
        U = w[: NU * N]
        # np.clip(U, lo, hi) is max-then-min: the same values, without clip's dispatch cost.
        np.maximum(U, self._u_lo_all, out=U)
        np.minimum(U, self._u_hi_all, out=U)
        self._pred.inputs["U"][:] = U
        self._pred()
        pred = self._pred.outputs
        cost = float(pred["J"][0])
        X = pred["X"].reshape(N + 1, NX).copy()  # column-major 5 x (N+1) == rows
        if not (math.isfinite(cost) and all_finite(X)):
            return self._fail(t0, xa, "non-finite prediction", iterations=iterations, status=status)
        why = self._degenerate(w, cost, xl, srl)
        if why:
            return self._degenerate_fallback(t0, xa, why, iterations=iterations)
        X[:, 4] = np.arctan2(np.sin(X[:, 4]), np.cos(X[:, 4]))
        X[0] = xa
        controls = U.reshape(N, NU).copy()
        # Warm start of the next step: plan and multipliers shifted by one period.
        ins = self._inputs
        x0, lam_x0, lam_g0 = ins["x0"], ins["lam_x0"], ins["lam_g0"]
        _shift_blocks(w, x0, N, NU)
        x0[NU * N :] = 0.0
        _shift_blocks(out["lam_x"], lam_x0, N, NU)
        lam_x0[NU * N :] = 0.0
        lam_g = out["lam_g"]
        _shift_blocks(lam_g, lam_g0, N, N_SLACK)
        _shift_blocks(lam_g, lam_g0, N, N_SLACK, N_SLACK * N)
        self._plan = controls
        self._plan_age = 0
        u = controls[0].copy()
        stats = SolveStats(time.perf_counter() - t0, iterations, status, success)
        return VPCResult(u, cost, X, controls, stats, False, "")

    def _envelope_reason(self, xl: list[float]) -> str:
        names = ("|z_dot|", "|psi|", "|omega|")
        units = ("m/s", "rad", "rad/s")
        for name, unit, v, lim in zip(names, units, xl[:3], self._envelope, strict=True):
            if abs(v) > lim:
                return (f"degenerate: state outside the model's envelope, {name} = {abs(v):.3g} {unit} > "
                        f"{ENVELOPE_FACTOR:g} x its bound ({lim:.3g} {unit})")
        return "degenerate: state outside the model's envelope"

    def _degenerate(self, w: FloatArray, cost: float, xl: list[float], sr: list[float]) -> str:
        """Why a usable-looking solution is degenerate ("" when it is not): scalar tests only."""
        s0, s1, s2, s3 = w[NU * self._N :].tolist()
        lim = self._slack_limit
        if s0 > lim[0] or s1 > lim[1] or s2 > lim[2] or s3 > lim[3]:
            names = ("z_dot", "psi", "omega", "sigma")
            name, s_k, s_lim = next(t for t in zip(names, (s0, s1, s2, s3), lim, strict=True) if t[1] > t[2])
            return f"degenerate: slack {s_k:.3g} on the {name} bound > {s_lim:.3g}"
        if cost > self._cost_max:
            return f"degenerate: J_s* {cost:.6g} above the worst admissible plan's {self._cost_max:.6g}"
        q0, q1 = self._q
        d_s, d_g = xl[3] - sr[0], xl[4] - sr[1]
        e_s, e_g = atan2(sin(d_s), cos(d_s)), atan2(sin(d_g), cos(d_g))
        floor = (q0 * e_s * e_s + q1 * e_g * e_g) * (1.0 - COST_RTOL) - 1e-15
        if cost < floor:
            return f"degenerate: J_s* {cost:.6g} below the current error's own cost {floor:.6g}"
        return ""

    def _degenerate_fallback(self, t0: float, xa: FloatArray, reason: str, *, iterations: int) -> VPCResult:
        """A degenerate solve: fresh solver instance (no poisoned QP working set) and cold start, then fallback."""
        self._fresh_solver()
        self._cold_start()
        return self._fallback(t0, xa, reason, iterations=iterations, status=DEGENERATE_STATUS)

    def _note_output(self, printed: list[str]) -> None:
        """Count what the solver tried to print (it never reaches stdout)."""
        lines = [line.strip() for line in "".join(printed).splitlines() if line.strip()]
        if lines:
            self.solver_messages += len(lines)
            self.last_solver_message = lines[-1][:200]

    def _fail(
        self,
        t0: float,
        xa: FloatArray | None,
        reason: str,
        *,
        iterations: int = 0,
        status: str = "failed",
    ) -> VPCResult:
        self._cold_start()  # a failed solve is no warm start
        return self._fallback(t0, xa, reason, iterations=iterations, status=status)

    def _fallback(
        self,
        t0: float,
        xa: FloatArray | None,
        reason: str,
        *,
        iterations: int = 0,
        status: str = "invalid_input",
    ) -> VPCResult:
        """Bounded control without a solution: the previous plan's next control, else hover."""
        N = self._N
        controls = np.tile(self._hover, (N, 1))
        if self._plan is not None:
            # The plan's last control only enters R u'u (it is pushed to F_min): never replayed.
            rest = self._plan[self._plan_age + 1 : N - 1]
            controls[: rest.shape[0]] = rest
            self._plan_age += 1
            if self._plan_age >= N - 2:
                self._plan = None
        np.clip(controls, self._u_lo, self._u_hi, out=controls)
        states = np.full((N + 1, NX), np.nan)
        if xa is not None:
            states[0] = xa
            # eq. (25) divides by sin(sigma): at a pole (the feature prediction clamps sigma to [0, pi])
            # the roll-out starts POLE_TOLERANCE off it, towards the sphere's inside, so its states and
            # J_s* stay finite. Anywhere else it is the model's roll-out from the state itself.
            x = xa.copy()
            sigma = float(x[3])
            if abs(math.sin(sigma)) < POLE_TOLERANCE:
                x[3] = sigma + math.copysign(POLE_TOLERANCE, math.cos(sigma))
            with np.errstate(all="ignore"):
                for k in range(N):
                    x = vpc_step(x, controls[k], self.cfg)
                    states[k + 1] = x
        stats = SolveStats(time.perf_counter() - t0, iterations, status, False)
        return VPCResult(controls[0].copy(), math.nan, states, controls, stats, True, reason)
