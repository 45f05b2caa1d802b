"""Compiled (numba) corrections of composite joints (:mod:`jointlimit.runtime.composite`).

:func:`correct_groups` does for every composite joint of every simulation row what
:meth:`CompositeJoint.correct_one` does, through the same plain-float functions
(:func:`composite.correct_angles`, :func:`composite.constraint_rows`,
:func:`composite.project_rates`, the hinge geometry of
:mod:`jointlimit.geometry.hinges`), compiled as they are: only the limiter call differs
(:func:`_limit`: the ball-joint kernels' cone, swing-twist and map corrections on the
group's frame,
with parameters from :func:`jointlimit.runtime.kernels.pack`), checking and correcting
without writing; :func:`write_groups` writes once everything (ball joints included)
passed. The results equal the Python path's bit for bit (tests compare them).

Numba cannot cache these kernels on disk (the limiter is passed to the shared
correction as a compiled function, which it keeps as a dynamic global), so each process
compiles them on first use (about 10 s on an idle machine, 36-52 s seen under load;
the README says so).

Parameters (:func:`pack`): ``cf`` (float64) a block of :data:`CF` per group (first-frame
axes, ``D``, ranges, reference angles, centre, limb axis, neutral direction); ``ci``
(int64) a header ``[ngroups, clip_velocity]`` and a block of :data:`CI` per group.
"""

from __future__ import annotations

import ctypes

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, register_jitable

from ..geometry import frames, hinges
from . import composite, kernels
from .kernels import F_A, F_P, HEADER, I_IDENT, NF, NI, as_pointer
from .status import MAX_RATE

__all__ = [
    "CF",
    "CI",
    "CompiledGroups",
    "GROUP_ERROR",
    "apply_all_ptrs",
    "descriptor",
    "ERR_NONFINITE_ANGLES",
    "correct_groups",
    "new_hints",
    "pack",
    "write_groups",
]

# the plain-float formulas, compiled as they are where a kernel calls them
for _fn in (
    hinges._wrap,
    hinges._rep,
    hinges._factor,
    hinges._product,
    hinges._inner,
    hinges._set_half,
    hinges._compose,
    hinges._pair_matrix,
    hinges._slot_coefficients,
    hinges._best1,
    hinges._best2,
    hinges._edges,
    hinges._solve_pair,
    hinges._distance2,
    hinges._nearest,
    hinges._rates,
    hinges._dot3,
    hinges._halves,
    hinges._compose_cs,
    hinges._axis,
    hinges._qdot,
    hinges._two_matrix,
    hinges._aim,
    composite._finite4,
    composite.project_work,
    composite._residual,
    composite._block_step,
):
    register_jitable(_fn)
# inlined where called: a call passing arrays costs their reference counting, more than
# the two-hinge arithmetic itself
for _fn in (
    hinges._point,
    composite.correct_angles,
    composite.constraint_rows,
    composite.ball_rows,
    composite.project_rates,
):
    register_jitable(inline="always")(_fn)


def _mujoco_function(name: str, *argtypes):
    """``name`` of the MuJoCo library the Python bindings load (the same file, so the
    same code), as a ctypes function numba can call; None where it is not found."""
    import glob
    import os

    import mujoco

    here = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        for path in sorted(glob.glob(os.path.join(here, pattern))):
            try:
                fn = getattr(ctypes.CDLL(path), name)
            except (OSError, AttributeError):
                continue
            fn.argtypes, fn.restype = list(argtypes), None
            return fn
    return None


_VP = ctypes.c_void_p
# mj_solveM(const mjModel* m, mjData* d, mjtNum* x, const mjtNum* y, int n)
_MJ_SOLVE_M = _mujoco_function("mj_solveM", _VP, _VP, _VP, _VP, ctypes.c_int)
#: False where the MuJoCo library was not found: composite joints then run the Python
#: path (which calls ``mujoco.mj_solveM``).
HAS_SOLVE = _MJ_SOLVE_M is not None


@intrinsic
def _voidptr(typingctx, addr):
    """An integer address as ``void*``."""
    sig = types.voidptr(addr)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


#: ``mj_solveM``'s address in this process (0 where the library was not found): kernels
#: take it as an argument and call it through :func:`_call_solve`, so that no address of
#: this process is compiled in and the kernels that solve can be cached on disk.
SOLVE_ADDR = ctypes.cast(_MJ_SOLVE_M, ctypes.c_void_p).value or 0 if HAS_SOLVE else 0


@intrinsic
def _call_solve(typingctx, fn, m, d, x, y):
    """``fn(m, d, x, y, 1)``: a call of the C function at address ``fn`` (int64) with
    ``mj_solveM``'s signature (four ``void*`` and an ``int``)."""
    sig = types.void(fn, m, d, x, y)

    def codegen(context, builder, signature, args):
        fn_addr, mp, dp, xp, yp = args
        vp = cgutils.voidptr_t
        fnty = ir.FunctionType(ir.VoidType(), [vp, vp, vp, vp, ir.IntType(32)])
        f = builder.inttoptr(fn_addr, fnty.as_pointer())
        builder.call(f, [mp, dp, xp, yp, ir.Constant(ir.IntType(32), 1)])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True, inline="always")
def _mass_solve(ctx, x, y):
    """``x = M^-1 y`` by ``mj_solveM`` (at address ``ctx[2]``) on the ``(mjModel*,
    mjData*)`` addresses ``ctx[:2]`` (x all 0 without an ``mjData`` or the function:
    :func:`composite.project_rates` then takes the rates' own metric)."""
    maddr, daddr, faddr = ctx
    if daddr == 0 or faddr == 0:
        for i in range(x.shape[0]):
            x[i] = 0.0
        return
    xp, yp = _voidptr(x.ctypes.data), _voidptr(y.ctypes.data)
    _call_solve(faddr, _voidptr(maddr), _voidptr(daddr), xp, yp)


# cf block: first-frame axes (3 x 3), D, lower, upper, reference, centre, limb, ndir
C_NAX, C_D, C_LO, C_HI, C_REF, C_CENTRE, C_LIMB, C_NDIR = 0, 9, 13, 16, 19, 22, 25, 28
CF = 31
# ci block: hinges, qpos addresses, dof addresses, has centre, twist free, holds twist
C_N, C_QADR, C_VADR, C_HAS_CENTRE, C_FREE, C_HOLDS = 0, 1, 4, 7, 8, 9
CI = 10
CI_HEADER = 2
# scratch of correct_groups: angles before, after, rates (3 each), composite.WORK and
# the half angles (composite.CS_SHAPE)
W_WORK = 9
W_CS = W_WORK + composite.WORK
#: Floats of scratch space :func:`correct_groups` takes.
GROUP_WORK = W_CS + 3 * 3 * 2
# error codes (encoded as 1 + 8 * (row * ngroups + group) + code): composite's, whose
# GROUP_ERRORS word them for both engines
ERR_NONFINITE_ANGLES = composite.ERR_ANGLES
ERR_NONFINITE_OUT = composite.ERR_ORIENTATION
ERR_NONFINITE_RATES = composite.ERR_RATES


def pack(composites, clip_velocity: bool, ball_vadr=()) -> tuple[np.ndarray, ...]:
    """``(cf, ci, fpar, ipar, wts, nbs, va)`` for :func:`correct_groups` (``va``: step
    4's dof table, :func:`composite.tree_dofs`: the groups', then those of the ball
    joints at ``ball_vadr``, projected together)."""
    ng = len(composites)
    cf = np.zeros(ng * CF)
    ci = np.zeros(CI_HEADER + ng * CI, dtype=np.int64)
    ci[0], ci[1] = ng, int(bool(clip_velocity))
    for g, cj in enumerate(composites):
        c, lim, b, ib = cj.chain, cj.limit, g * CF, CI_HEADER + g * CI
        n = c.size
        cf[b + C_NAX : b + C_NAX + 3 * n] = c._nax.ravel()
        cf[b + C_D : b + C_D + 4] = c._d
        cf[b + C_LO : b + C_LO + n] = c.lower
        cf[b + C_HI : b + C_HI + n] = c.upper
        cf[b + C_REF : b + C_REF + n] = cj.ref
        if cj.centre is not None:
            cf[b + C_CENTRE : b + C_CENTRE + n] = cj.centre
        cf[b + C_LIMB : b + C_LIMB + 3] = lim.limb_axis
        cf[b + C_NDIR : b + C_NDIR + 3] = lim.neutral_direction
        ci[ib + C_N] = n
        ci[ib + C_QADR : ib + C_QADR + n] = cj.qadr
        ci[ib + C_VADR : ib + C_VADR + n] = cj.vadr
        ci[ib + C_HAS_CENTRE] = int(cj.centre is not None)
        ci[ib + C_FREE] = composite.free_code(lim)
        ci[ib + C_HOLDS] = int(lim.holds_twist)
    zeros = [0] * ng
    fpar, ipar, wts, nbs = kernels.pack([cj.limit for cj in composites], zeros, zeros, False)
    return cf, ci, fpar, ipar, wts, nbs, composite.tree_dofs(composites, ball_vadr)


def new_hints(ci: np.ndarray, nsim: int = 1) -> np.ndarray:
    """Map-node hints ``(nsim, ngroups)``, unset (-1)."""
    return np.full((nsim, int(ci[0])), -1, dtype=np.int64)


@numba.njit(cache=False, inline="always")
def _view2(a, start, rows, cols):
    """``a[start : start + rows * cols]`` as a C-contiguous ``(rows, cols)`` array over
    the same memory (a compiled reshape calls into numba's runtime: ~50 ns)."""
    addr = numba.int64(a.ctypes.data) + 8 * start
    return numba.carray(as_pointer(addr, numba.float64), (rows, cols))


@numba.njit(cache=False, inline="always")
def _view3(a, start, shape):
    """As :func:`_view2`, three dimensions."""
    addr = numba.int64(a.ctypes.data) + 8 * start
    return numba.carray(as_pointer(addr, numba.float64), shape)


# kernels.limit_in_map itself, inlined here (its call passes four arrays, which costs
# more than the cone's arithmetic)
_limit_in_map = numba.njit(cache=False, inline="always")(
    getattr(kernels.limit_in_map, "py_func", kernels.limit_in_map)  # NUMBA_DISABLE_JIT: itself
)


@numba.njit(cache=False)  # reads kernels' layout: never a stale cache
def _limit(q, ctx):
    """JointLimit.correct_one for group ``j`` with the ball-joint kernels' limiters:
    ``(moved, orientation)``."""
    fpar, ipar, wts, nbs, j, hints = ctx
    ib, fb = HEADER + j * NI, j * NF
    ident = ipar[ib + I_IDENT]
    p = (fpar[fb + F_P], fpar[fb + F_P + 1], fpar[fb + F_P + 2], fpar[fb + F_P + 3])
    a = (fpar[fb + F_A], fpar[fb + F_A + 1], fpar[fb + F_A + 2], fpar[fb + F_A + 3])
    if ident:
        mw, mx, my, mz = q
    else:
        mw, mx, my, mz = frames.to_map_floats(p, a, q)
    changed, ow, ox, oy, oz, hint = _limit_in_map(
        mw, mx, my, mz, fpar, ipar, wts, nbs, ib, fb, hints[j]
    )
    hints[j] = hint
    if not changed or (ow == mw and ox == mx and oy == my and oz == mz):
        return False, q
    o = (ow, ox, oy, oz)
    if not ident:
        o = frames.from_map_floats(p, a, o)
    if o[0] * q[0] + o[1] * q[1] + o[2] * q[2] + o[3] * q[3] < 0.0:
        o = (-o[0], -o[1], -o[2], -o[3])
    return True, o


@numba.njit(cache=False, inline="always")  # not cacheable: see the module docstring
def _correct_groups(qpos, qvel, cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work):
    """Check and correct every group of every row of ``qpos (nsim, nq)`` / ``qvel
    (nsim, nv)`` without writing: ``moved (nsim, ngroups)`` (int64) says which moved,
    ``out_q (nsim, ngroups, 3)`` holds their new angles and ``out_v (nsim, ngroups, 2,
    3)`` their velocity rows (:func:`composite.constraint_rows`, with clip_velocity);
    ``work`` is :data:`GROUP_WORK` floats of scratch (no allocation here). Returns 0,
    or an encoded error."""
    nsim, ng, clip = qpos.shape[0], ci[0], ci[1]
    t0, new, rates = work[0:3], work[3:6], work[6:9]
    cwork = work[W_WORK:W_CS]
    cs = _view3(work, W_CS, (3, 3, 2))
    for s in range(nsim):
        for g in range(ng):
            b, ib = g * CF, CI_HEADER + g * CI
            n = ci[ib + C_N]
            moved[s, g] = 0
            for k in range(n):
                t0[k] = qpos[s, ci[ib + C_QADR + k]] - cf[b + C_REF + k]
                if not abs(t0[k]) <= composite.MAX_HINGE_ANGLE:  # NaN too
                    return 1 + 8 * (s * ng + g) + ERR_NONFINITE_ANGLES
            nax = _view2(cf, b + C_NAX, 3, 3)
            d = (cf[b + C_D], cf[b + C_D + 1], cf[b + C_D + 2], cf[b + C_D + 3])
            lo = cf[b + C_LO : b + C_LO + n]
            hi = cf[b + C_HI : b + C_HI + n]
            centre = cf[b + C_CENTRE : b + C_CENTRE + n]
            limb = (cf[b + C_LIMB], cf[b + C_LIMB + 1], cf[b + C_LIMB + 2])
            ctx = (fpar, ipar, wts, nbs, g, hints[s])
            status, q = composite.correct_angles(
                nax,
                n,
                d,
                lo,
                hi,
                t0,
                centre,
                ci[ib + C_HAS_CENTRE] != 0,
                limb,
                ci[ib + C_FREE],
                _limit,
                ctx,
                new,
                cwork,
                cs,
            )
            if status == 0:
                continue
            if status < 0:
                return 1 + 8 * (s * ng + g) + ERR_NONFINITE_OUT
            for k in range(n):
                out_q[s, g, k] = new[k] + cf[b + C_REF + k]
            if clip:
                for k in range(n):
                    rates[k] = qvel[s, ci[ib + C_VADR + k]]
                    if not abs(rates[k]) <= MAX_RATE:  # finite, not diverged
                        return 1 + 8 * (s * ng + g) + ERR_NONFINITE_RATES
                ndir = (cf[b + C_NDIR], cf[b + C_NDIR + 1], cf[b + C_NDIR + 2])
                rows = out_v[s, g]
                for k in range(3):
                    rows[0, k] = 0.0
                    rows[1, k] = 0.0
                composite.constraint_rows(nax, n, cs[1], q, limb, ndir, ci[ib + C_HOLDS] != 0, rows)
            moved[s, g] = 1
    return 0


@numba.njit(cache=False)
def correct_groups(qpos, qvel, cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work):
    """:func:`_correct_groups` (the body, inlined where the calls by address run it)."""
    return _correct_groups(
        qpos, qvel, cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work
    )


@numba.njit(cache=True, inline="always")
def write_groups(qpos, ci, moved, out_q):
    """Write the angles :func:`correct_groups` left in ``out_q``."""
    ng = ci[0]
    for s in range(qpos.shape[0]):
        for g in range(ng):
            if moved[s, g]:
                ib = CI_HEADER + g * CI
                for k in range(ci[ib + C_N]):
                    qpos[s, ci[ib + C_QADR + k]] = out_q[s, g, k]


@numba.njit(cache=False, inline="always")
def _project_all(
    qpos, qvel, ci, gmoved, out_v, bpar, bstate, rows, va, moved, maddr, daddr, solve_addr, work
):
    """Step 4 of :mod:`composite` for one simulation after everything was written: the
    groups that moved (``gmoved (1, ng)``, their rows in ``out_v (1, ng, 2, 3)``) and the
    ball joints that the ball kernel moved (``bstate``'s flags; ``bpar = (fpar, ipar)``
    its parameters, ``ipar[0]`` ball joints, none where it is 0), projected together in
    the mass matrix of the ``mjData`` at ``daddr`` (0: none), solved by the function at
    ``solve_addr`` (:data:`SOLVE_ADDR`). ``rows (ng + nb, 2, 3)``,
    ``moved (ng + nb)``: scratch; ``va``: :func:`tree_dofs`' table; ``work``: at least
    :func:`composite.project_work` of ``ng + nb`` floats, else allocated here."""
    if ci[1] == 0:
        return
    ng = gmoved.shape[1]
    fpar, ipar = bpar
    nb = ipar[0]
    active = False
    for g in range(ng):
        moved[g] = gmoved[0, g]
        if moved[g] != 0:
            active = True
            for a in range(2):
                for k in range(3):
                    rows[g, a, k] = out_v[0, g, a, k]
    for j in range(nb):
        b = ng + j
        moved[b] = bstate[0, j * kernels.SI + kernels.S_MOVED]
        if moved[b] == 0:
            continue
        active = True
        ib, fb = kernels.HEADER + j * kernels.NI, j * kernels.NF
        qa = ipar[ib + kernels.I_QADR]
        q = (qpos[0, qa], qpos[0, qa + 1], qpos[0, qa + 2], qpos[0, qa + 3])
        limb = (fpar[fb + kernels.F_L], fpar[fb + kernels.F_L + 1], fpar[fb + kernels.F_L + 2])
        ndir = (fpar[fb + kernels.F_N], fpar[fb + kernels.F_N + 1], fpar[fb + kernels.F_N + 2])
        for a in range(2):
            for k in range(3):
                rows[b, a, k] = 0.0
        composite.ball_rows(q, limb, ndir, ipar[ib + kernels.I_HOLDS] != 0, rows[b])
    if not active:
        return
    need = composite.project_work(ng + nb, qvel.shape[1])
    if work.shape[0] < need:
        work = np.empty(need)
    composite.project_rates(
        qvel[0], rows, va, moved, ng + nb, _mass_solve, (maddr, daddr, solve_addr), work
    )


# ------------------------------------------------------- calls by address (descriptor)
# As kernels.descriptor: the addresses and sizes of one JointLimits' group arrays, so
# that a call passes four integers (numba checks the type of every array argument at
# each call, ~0.1-0.2 us apiece: twelve of them cost more than the correction).
(
    G_CF, G_NCF, G_CI, G_NCI, G_FPAR, G_NF, G_IPAR, G_NI, G_WTS, G_NW, G_NBS,
    G_HINTS, G_MOVED, G_OUTQ, G_OUTV, G_NG, G_NQ, G_NV, G_WORK, G_VA, G_MODEL,
    G_PWORK, G_NPW, G_ROWS, G_ALLMOVED, G_NB, G_NOBALL, G_SOLVE,
) = range(28)  # fmt: skip
GD = 28
#: :func:`apply_all_ptrs` returns ``-(GROUP_ERROR + code)`` for a group's failure (a
#: ball joint's failure is the ball kernel's own negative code, above it).
GROUP_ERROR = 1 << 40


def descriptor(params, hints, moved, out_q, out_v, work, pwork, model, tree) -> np.ndarray:
    """The descriptor of :func:`pack`'s ``params``, one simulation's buffers (rows of
    :class:`CompiledGroups`), ``model`` (whose ``mjModel*`` step 4 solves with) and
    ``tree = (rows, moved, noball)``: step 4's rows and flags of the groups and the ball
    joints together, and a ball ``ipar`` of no joints."""
    cf, ci, fpar, ipar, wts, nbs, va = params
    rows, allmoved, noball = tree
    nq, nv = model.nq, model.nv
    arrays = (cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work, pwork)
    for a in (*arrays, rows, allmoved, noball):
        if not a.flags.c_contiguous:
            raise ValueError("kernel arrays must be C-contiguous")
    d = np.zeros(GD, dtype=np.int64)
    d[[G_CF, G_NCF, G_CI, G_NCI]] = cf.ctypes.data, cf.size, ci.ctypes.data, ci.size
    d[[G_FPAR, G_NF, G_IPAR, G_NI]] = fpar.ctypes.data, fpar.size, ipar.ctypes.data, ipar.size
    d[[G_WTS, G_NW, G_NBS]] = wts.ctypes.data, len(wts), nbs.ctypes.data
    d[[G_HINTS, G_MOVED, G_OUTQ, G_OUTV]] = (
        hints.ctypes.data,
        moved.ctypes.data,
        out_q.ctypes.data,
        out_v.ctypes.data,
    )
    d[[G_NG, G_NQ, G_NV, G_WORK]] = ci[0], nq, nv, work.ctypes.data
    d[[G_VA, G_MODEL, G_PWORK, G_NPW]] = (
        va.ctypes.data,
        model._address,
        pwork.ctypes.data,
        pwork.size,
    )
    d[[G_ROWS, G_ALLMOVED, G_NB, G_NOBALL, G_SOLVE]] = (
        rows.ctypes.data,
        allmoved.ctypes.data,
        len(rows) - ci[0],
        noball.ctypes.data,
        SOLVE_ADDR,
    )
    return d


@numba.njit(cache=False, inline="always")
def groups_at(g):
    """``(cf, ci, fpar, ipar, wts, nbs, va)`` of a group descriptor, over the same
    memory."""
    cf = numba.carray(as_pointer(g[G_CF], numba.float64), g[G_NCF])
    ci = numba.carray(as_pointer(g[G_CI], numba.int64), g[G_NCI])
    fpar = numba.carray(as_pointer(g[G_FPAR], numba.float64), g[G_NF])
    ipar = numba.carray(as_pointer(g[G_IPAR], numba.int64), g[G_NI])
    wts = numba.carray(as_pointer(g[G_WTS], numba.float64), (g[G_NW], kernels.WROW))
    nbs = numba.carray(as_pointer(g[G_NBS], numba.int64), (g[G_NW], kernels.NB_BALL + kernels.BALL))
    va = numba.carray(as_pointer(g[G_VA], numba.int64), (g[G_NG] + g[G_NB], 4))
    return cf, ci, fpar, ipar, wts, nbs, va


@numba.njit(cache=False, inline="always")
def _ball_params(ball, g):
    """``(fpar, ipar)`` of the ball kernels' descriptor at ``ball`` (0: none, an
    ``ipar`` of no joints)."""
    if ball == 0:
        noball = numba.carray(as_pointer(g[G_NOBALL], numba.int64), 2)
        return numba.carray(as_pointer(g[G_NOBALL], numba.float64), 0), noball
    desc = numba.carray(as_pointer(ball, numba.int64), kernels.ND)
    bf, bi, _, _ = kernels.params_at(desc)
    return bf, bi


@numba.njit(cache=False, inline="always")
def _tree_buffers(g):
    """The group descriptor ``g``'s own step-4 rows and flags (one caller at a time)."""
    nall = g[G_NG] + g[G_NB]
    rows = numba.carray(as_pointer(g[G_ROWS], numba.float64), (nall, 2, 3))
    return rows, numba.carray(as_pointer(g[G_ALLMOVED], numba.int64), nall)


@numba.njit(cache=False, inline="always")
def _project_at(g, ball, qpos, qvel, moved, out_v, bstate, maddr, daddr, work, rows, allmoved):
    """:func:`_project_all` with the group descriptor ``g``'s tables, the ball kernels'
    descriptor at ``ball`` and the scratch ``rows``/``allmoved`` (``g[G_NG] +
    g[G_NB]`` entries)."""
    ci = numba.carray(as_pointer(g[G_CI], numba.int64), g[G_NCI])
    nall = g[G_NG] + g[G_NB]
    va = numba.carray(as_pointer(g[G_VA], numba.int64), (nall, 4))
    _project_all(
        qpos, qvel, ci, moved, out_v, _ball_params(ball, g), bstate, rows, va, allmoved,
        maddr, daddr, g[G_SOLVE], work,
    )  # fmt: skip


@numba.njit(cache=False, inline="always")
def apply_all(qpos, qvel, ball, g, hints, moved, out_q, out_v, daddr):
    """Groups checked and corrected (nothing written), then the ball joints of the
    kernels' descriptor ``ball`` (its address; 0: none) checked, corrected and written,
    then the groups written and the velocities projected (with the mass matrix of the
    ``mjData`` at ``daddr``): the number of joints moved, a ball joint's negative code,
    or ``-(GROUP_ERROR + code)`` (nothing written either way)."""
    cf, ci, fpar, ipar, wts, nbs, va = groups_at(g)
    work = numba.carray(as_pointer(g[G_WORK], numba.float64), GROUP_WORK)
    code = _correct_groups(
        qpos, qvel, cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work
    )
    if code:
        return -(GROUP_ERROR + code)
    n = 0
    state = numba.carray(as_pointer(g[G_NOBALL], numba.int64), (1, 0))
    if ball != 0:
        desc = numba.carray(as_pointer(ball, numba.int64), kernels.ND)
        bf, bi, bw, bn = kernels.params_at(desc)
        state = numba.carray(
            as_pointer(desc[kernels.D_STATE], numba.int64), (1, desc[kernels.D_NS])
        )
        scratch = numba.carray(
            as_pointer(desc[kernels.D_SCRATCH], numba.float64), (1, desc[kernels.D_NSC])
        )
        n = kernels.apply_kernel(qpos, qvel, bf, bi, bw, bn, state, scratch)
        if n < 0:
            return n
    write_groups(qpos, ci, moved, out_q)
    pwork = numba.carray(as_pointer(g[G_PWORK], numba.float64), g[G_NPW])
    rows, allmoved = _tree_buffers(g)
    _project_at(g, ball, qpos, qvel, moved, out_v, state, g[G_MODEL], daddr, pwork, rows, allmoved)
    for k in range(moved.shape[1]):
        n += moved[0, k]
    return n


@numba.njit(cache=False)  # calls correct_groups
def correct_groups_at(gaddr, qpos, qvel, hints, moved, out_q, out_v, work):
    """:func:`correct_groups` of one simulation with the parameters of the group
    descriptor at ``gaddr`` and the caller's buffers (the compiled callback's)."""
    g = numba.carray(as_pointer(gaddr, numba.int64), GD)
    cf, ci, fpar, ipar, wts, nbs, va = groups_at(g)
    return _correct_groups(
        qpos, qvel, cf, ci, fpar, ipar, wts, nbs, va, hints, moved, out_q, out_v, work
    )


@numba.njit(cache=False)
def write_groups_at(
    gaddr, ball, bstate, maddr, daddr, qpos, qvel, moved, out_q, out_v, work, rows, allmoved
):
    """:func:`write_groups` and step 4 (:func:`_project_all`, with the ball joints of
    the ball kernels' descriptor at ``ball`` that ``bstate`` marks moved) after
    :func:`correct_groups_at` and the ball kernel (``maddr``, ``daddr``: the callback's
    ``mjModel*`` and ``mjData*``; ``work``, ``rows``, ``allmoved``: the caller's
    scratch, :data:`PROJECT_STACK` floats and the tree's entries): the number of groups
    moved."""
    g = numba.carray(as_pointer(gaddr, numba.int64), GD)
    ci = numba.carray(as_pointer(g[G_CI], numba.int64), g[G_NCI])
    write_groups(qpos, ci, moved, out_q)
    _project_at(g, ball, qpos, qvel, moved, out_v, bstate, maddr, daddr, work, rows, allmoved)
    n = 0
    for k in range(moved.shape[1]):
        n += moved[0, k]
    return n


@numba.njit(cache=True)  # (no address of this process compiled in: cached on disk)
def apply_balls_ptrs(ball_addr, gdesc_addr, qpos_addr, qvel_addr, data_addr):
    """The ball kernel on one ``MjData``'s ``qpos``/``qvel`` (at these addresses; its
    descriptor at ``ball_addr`` packed with clip_velocity off), then step 4 on the ball
    joints it moved, with the mass matrix of the ``mjData`` at ``data_addr``
    (``gdesc_addr``: a group descriptor of no groups, :class:`CompiledGroups`). The
    number of joints moved, or the ball kernel's negative code (nothing written)."""
    desc = numba.carray(as_pointer(ball_addr, numba.int64), kernels.ND)
    fpar, ipar, wts, nbs = kernels.params_at(desc)
    state = numba.carray(as_pointer(desc[kernels.D_STATE], numba.int64), (1, desc[kernels.D_NS]))
    scratch = numba.carray(
        as_pointer(desc[kernels.D_SCRATCH], numba.float64), (1, desc[kernels.D_NSC])
    )
    qpos = numba.carray(as_pointer(qpos_addr, numba.float64), (1, desc[kernels.D_NQ]))
    qvel = numba.carray(as_pointer(qvel_addr, numba.float64), (1, desc[kernels.D_NV]))
    n = kernels.apply_kernel(qpos, qvel, fpar, ipar, wts, nbs, state, scratch)
    if n > 0:
        g = numba.carray(as_pointer(gdesc_addr, numba.int64), GD)
        moved = numba.carray(as_pointer(g[G_MOVED], numba.int64), (1, 0))
        out_v = numba.carray(as_pointer(g[G_OUTV], numba.float64), (1, 0, 2, 3))
        pwork = numba.carray(as_pointer(g[G_PWORK], numba.float64), g[G_NPW])
        rows, allmoved = _tree_buffers(g)
        _project_at(
            g, ball_addr, qpos, qvel, moved, out_v, state, g[G_MODEL], data_addr, pwork,
            rows, allmoved,
        )  # fmt: skip
    return n


#: Floats of step-4 scratch the compiled callback keeps on its stack (models whose
#: :func:`composite.project_work` is larger allocate it per call).
PROJECT_STACK = 1024


@numba.njit(cache=False)  # calls correct_groups
def apply_all_ptrs(ball_addr, gdesc_addr, qpos_addr, qvel_addr, data_addr):
    """:func:`apply_all` on the arrays of the descriptors at these addresses and the
    ``qpos``/``qvel`` at those, with the mass matrix of the ``mjData`` at
    ``data_addr`` (the one they belong to)."""
    g = numba.carray(as_pointer(gdesc_addr, numba.int64), GD)
    ng = g[G_NG]
    hints = numba.carray(as_pointer(g[G_HINTS], numba.int64), (1, ng))
    moved = numba.carray(as_pointer(g[G_MOVED], numba.int64), (1, ng))
    out_q = numba.carray(as_pointer(g[G_OUTQ], numba.float64), (1, ng, 3))
    out_v = numba.carray(as_pointer(g[G_OUTV], numba.float64), (1, ng, 2, 3))
    qpos = numba.carray(as_pointer(qpos_addr, numba.float64), (1, g[G_NQ]))
    qvel = numba.carray(as_pointer(qvel_addr, numba.float64), (1, g[G_NV]))
    return apply_all(qpos, qvel, ball_addr, g, hints, moved, out_q, out_v, data_addr)


class CompiledGroups:
    """The compiled engine of one JointLimits' composite joints: parameters, per-row
    map-node hints and output buffers."""

    def __init__(self, composites, clip_velocity: bool, model, ball_vadr=()):
        self.composites = list(composites)
        self.params = pack(self.composites, clip_velocity, ball_vadr)
        self._rows = 0
        ng = len(self.composites)
        nall = ng + len(ball_vadr)
        self.tree = (
            np.zeros((nall, 2, 3)),
            np.zeros(nall, dtype=np.int64),
            np.zeros(2, dtype=np.int64),  # a ball ipar of no joints
        )
        # one simulation's buffers, for apply_all_ptrs and the compiled callback
        self.row = (
            new_hints(self.params[1], 1),
            np.zeros((1, ng), dtype=np.int64),
            np.zeros((1, ng, 3)),
            np.zeros((1, ng, 2, 3)),
        )
        self.work = np.zeros(GROUP_WORK)
        self.pwork = np.zeros(composite.project_work(nall, model.nv))
        self.model = model  # (its address is in the descriptor)
        self.descriptor = descriptor(
            self.params, *self.row, self.work, self.pwork, model, self.tree
        )
        self.descriptor_addr = int(self.descriptor.ctypes.data)
        self.ball_addr = 0  # the ball joints' kernel descriptor (set by composite._engine)

    # the compiled entries and the error base, at hand for composite.apply and
    # JointLimits.apply
    apply_all_ptrs = staticmethod(apply_all_ptrs)
    apply_balls_ptrs = staticmethod(apply_balls_ptrs)
    GROUP_ERROR = GROUP_ERROR

    def set_clip(self, clip: bool) -> None:
        self.params[1][1] = int(clip)

    def _buffers(self, nsim: int):
        if self._rows != nsim:
            ng = len(self.composites)
            self.hints = new_hints(self.params[1], nsim)
            self.moved = np.zeros((nsim, ng), dtype=np.int64)
            self.out_q = np.zeros((nsim, ng, 3))
            self.out_v = np.zeros((nsim, ng, 2, 3))
            self._rows = nsim
        return self.hints, self.moved, self.out_q, self.out_v

    def correct(self, qpos2, qvel2, clip: bool) -> int:
        """:func:`correct_groups` on ``(nsim, nq)`` / ``(nsim, nv)`` rows; the error code."""
        ci = self.params[1]
        keep = ci[1]  # the limits' own setting, which apply_all_ptrs reads
        ci[1] = int(clip)
        try:
            bufs = self._buffers(len(qpos2))
            return correct_groups(qpos2, qvel2, *self.params, *bufs, self.work)
        finally:
            ci[1] = keep

    def write(self, qpos2) -> None:
        """Write :meth:`correct`'s angles (step 4 runs in :func:`composite.commit_batch`)."""
        write_groups(qpos2, self.params[1], self.moved, self.out_q)

    def decode(self, code: int) -> tuple[int, int, int]:
        """``(row, group, error)`` of :meth:`correct`'s code."""
        rest, err = divmod(code - 1, 8)
        row, group = divmod(rest, len(self.composites))
        return row, group, err
