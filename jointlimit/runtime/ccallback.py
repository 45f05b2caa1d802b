"""A compiled MuJoCo control callback: :meth:`JointLimits.attached` with ``compiled=True``.

The Python dispatcher of :mod:`jointlimit.runtime.attach` costs a Python call per physics step,
which is as long as the step of a small arm. Here the same correction runs as a C
function (a numba ``cfunc``) installed with ``mujoco.set_mjcb_control``: MuJoCo calls it
with its ``mjModel*`` and ``mjData*``, and it corrects ``d->qpos`` / ``d->qvel`` in place
with :func:`jointlimit.runtime.kernels.apply_kernel`, the kernel of the explicit numba engine,
and composite joints (groups of hinges) with :mod:`jointlimit.runtime.hinge_kernels`'
``correct_groups`` / ``write_groups``, as :meth:`JointLimits.apply` does: every group and
ball joint checked before anything is written.

How it finds things
-------------------
* **Which limits**: a registry (one int64 row per attached :class:`JointLimits`, at most
  :data:`MAX_ATTACHED`) holds the ``mjModel`` address and the address of the limits'
  :func:`jointlimit.runtime.kernels.descriptor` (its parameter arrays). The callback compares
  the model pointer it gets with each row. The arrays stay owned by their
  ``JointLimits``, which the registry keeps alive while attached. ``mujoco.batch`` runs
  its simulations on a copy of the model unless told ``batch.set_models(model)``; with
  that, the batch's threads call this callback inside every simulation's step.
* **Per-MjData state**: each call keeps its pending writes on its own stack (MuJoCo's
  threads may call at once: ``mujoco.rollout``, ``mujoco.batch``), and the map-node
  hints of an ``MjData`` live in the row of a :data:`HINT_ROWS`-row table that its
  address hashes to; two MjData sharing a row only cost each other map scans, never a
  different result.
* **Where qpos is**: the byte offsets of ``qpos``, ``qvel`` and ``time`` in ``mjData``
  and of ``nq``, ``nv``, ``opt.timestep`` / ``opt.integrator`` in ``mjModel`` come from MuJoCo's own
  struct descriptions (``mujoco.introspect``), laid out with ctypes, and are checked
  against a live ``MjData``/``MjModel`` before anything is installed (the pointers
  read at those offsets must be the arrays' addresses, and so on). A MuJoCo whose
  layout does not check out raises :class:`RuntimeError`; nothing is ever written
  through an unchecked offset.
* **What it writes**: only the ``qpos``/``qvel`` of a call whose ``mjModel`` is a
  registered one and whose ``nq``/``nv`` equal the sizes the limits were built for (a
  mismatch is recorded as a failure and nothing is written). A call for an
  unregistered ``mjModel`` with a registered one's ``nq``/``nv`` (a copy of it, the
  same file loaded again: its joint layout cannot be checked from here) writes
  nothing and is counted in that row, and :meth:`JointLimits.attached` reports it
  when its block ends. An ``mjData`` carries no
  sizes of its own: ``mj_step(m, d)`` with a ``d`` of another model is MuJoCo's own
  out-of-bounds access before this callback runs (the Python bindings do not check it).

Semantics (the Python dispatcher's, except for errors)
------------------------------------------------------
* it corrects at every call, and under RK4 only at the first of a step's four calls
  (the next three come at ``t + h/2, t + h/2, t + h``); the integrator and timestep
  are read from the model at each call. The RK4 bookkeeping is per model and assumes
  that one thread at a time steps that model's data (``mj_step`` in a loop, with any
  number of ``MjData``); ``mujoco.rollout`` on several threads is served correctly
  with the other integrators, not with RK4;
* a step whose state fails a check (a non-finite or zero quaternion, a non-finite
  velocity) is left untouched, the first such failure is recorded, and
  :meth:`JointLimits.attached` raises it as :class:`JointLimitError` when its block
  ends (a C callback cannot raise into Python). MuJoCo's own ``mj_checkPos`` /
  ``mj_checkVel`` reset a non-finite state at the start of ``mj_step`` anyway;
* it cannot chain a callback installed before it: attaching refuses then;
* compiling a model (``MjModel.from_xml_*``) works while it is installed: MuJoCo's
  restriction is on Python callbacks only.
"""

from __future__ import annotations

import ctypes
import threading
import time

import mujoco
import numba
import numpy as np
from llvmlite import binding as llvm_binding
from llvmlite import ir as llvm_ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from . import hinge_kernels, kernels
from .kernels import address, as_pointer, params_at
from .status import ERR_MODEL_SIZE, AttachError

__all__ = ["MAX_ATTACHED", "available", "layout"]

#: How many JointLimits (models) the compiled callback serves at once.
MAX_ATTACHED = 16

# Registry row: int64 fields
R_MODEL, R_DESC = 0, 1  # mjModel address; the JointLimits' kernels.descriptor address
R_LAST_D, R_PENDING, R_T0 = 2, 3, 4  # RK4 stage tracking (R_T0 holds float bits)
R_COUNT, R_ERR, R_ERR_T = 5, 6, 7  # corrections; first error code and its time (bits)
R_HINTS = 8  # address of the JointLimits' per-MjData hint table (HINT_ROWS rows)
# calls for an unregistered mjModel with this row's nq/nv (a copy?), the first one's time
R_OTHER, R_OTHER_T = 9, 10
# composite joints: the JointLimits' hinge_kernels.descriptor address (0: none) and its
# per-MjData hint table (HINT_ROWS rows, one column per group)
R_GDESC, R_GHINTS = 11, 12
R_BUSY = 13  # calls in flight for this row (a block ending waits for them)
NR = 16  # (a row per cache line: the rows of two models never share one)

#: Rows of the per-MjData hint tables: an MjData's hints live in the row its address
#: hashes to (two MjData sharing a row only cost each other map scans).
HINT_ROWS = 8192

_RK4 = int(mujoco.mjtIntegrator.mjINT_RK4)


# -------------------------------------------------------------------- struct layout
_SCALARS = {
    "mjtNum": ctypes.c_double,
    "mjtSize": ctypes.c_int64,
    "mjtBool": ctypes.c_uint8,
    "mjtByte": ctypes.c_uint8,
    "int": ctypes.c_int,
    "size_t": ctypes.c_size_t,
    "uintptr_t": ctypes.c_size_t,
    "float": ctypes.c_float,
}


def _ctype(t, structs):
    from mujoco.introspect import ast_nodes as ast

    if isinstance(t, ast.PointerType):
        return ctypes.c_void_p
    if isinstance(t, ast.ArrayType):
        inner = _ctype(t.inner_type, structs)
        for n in reversed(t.extents):
            inner = inner * n
        return inner
    if isinstance(t, ast.ValueType):
        if t.name in _SCALARS:
            return _SCALARS[t.name]
        if t.name in structs:
            return _struct(t.name, structs, None)
    raise TypeError(f"cannot lay out {t!r}")


def _struct(name: str, structs, stop: str | None):
    """A ctypes Structure of MuJoCo's struct ``name``, up to field ``stop`` inclusive."""
    fields = []
    for f in structs[name].fields:
        if not hasattr(f, "type"):  # an anonymous union: only before the fields we need
            raise TypeError(f"cannot lay out an anonymous member of {name}")
        fields.append((f.name, _ctype(f.type, structs)))
        if f.name == stop:
            break
    return type(f"_{name}", (ctypes.Structure,), {"_fields_": fields})


_LAYOUT: dict | None = None
_LOCK = threading.Lock()


def layout() -> dict[str, int]:
    """Byte offsets ``{"qpos", "qvel", "time", "nq", "nv", "timestep", "integrator"}``
    and ``"size_bytes"`` (the width of ``nq``/``nv``: 4 or 8), checked against live
    MuJoCo objects (once per process).

    Raises:
        RuntimeError: this MuJoCo's layout could not be derived or did not check out.
    """
    global _LAYOUT
    with _LOCK:
        if _LAYOUT is None:
            _LAYOUT = _derive_layout()
        return dict(_LAYOUT)


def _derive_layout() -> dict[str, int]:
    try:
        from mujoco.introspect import structs as intro

        s = intro.STRUCTS
        data_t = _struct("mjData", s, "qvel")
        model_t = _struct("mjModel", s, "opt")
        opt_t = _struct("mjOption", s, None)
        off = {
            "qpos": data_t.qpos.offset,
            "qvel": data_t.qvel.offset,
            "time": data_t.time.offset,
            "nq": model_t.nq.offset,
            "nv": model_t.nv.offset,
            "size_bytes": model_t.nq.size,
            "timestep": model_t.opt.offset + opt_t.timestep.offset,
            "integrator": model_t.opt.offset + opt_t.integrator.offset,
        }
        if model_t.nv.size != off["size_bytes"] or off["size_bytes"] not in (4, 8):
            raise TypeError(f"nq/nv of {model_t.nq.size}/{model_t.nv.size} bytes")
    except Exception as exc:  # an unexpected introspection format
        raise RuntimeError(
            f"compiled callback: cannot derive MuJoCo {mujoco.__version__}'s struct layout "
            f"({type(exc).__name__}: {exc}); use attached() without compiled=True"
        ) from exc
    # check on two live models of different sizes
    for xml in (_PROBE_A, _PROBE_B):
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        d.time = 0.123456789
        m.opt.timestep = 0.00123
        size_t = ctypes.c_int64 if off["size_bytes"] == 8 else ctypes.c_int32
        checks = [
            size_t.from_address(m._address + off["nq"]).value == m.nq,
            size_t.from_address(m._address + off["nv"]).value == m.nv,
            ctypes.c_void_p.from_address(d._address + off["qpos"]).value == d.qpos.ctypes.data,
            ctypes.c_void_p.from_address(d._address + off["qvel"]).value == d.qvel.ctypes.data,
            ctypes.c_double.from_address(d._address + off["time"]).value == d.time,
            ctypes.c_double.from_address(m._address + off["timestep"]).value == 0.00123,
            ctypes.c_int.from_address(m._address + off["integrator"]).value
            == int(m.opt.integrator),
        ]
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        checks.append(ctypes.c_int.from_address(m._address + off["integrator"]).value == _RK4)
        if not all(checks):
            raise RuntimeError(
                f"compiled callback: MuJoCo {mujoco.__version__}'s struct layout did not "
                "check out against a live MjData; use attached() without compiled=True"
            )
    return off


_PROBE_A = """<mujoco><worldbody><body><joint type="ball"/><geom size=".1"/>
<body pos="0 0 -.3"><joint type="hinge"/><geom size=".1"/></body></body></worldbody></mujoco>"""
_PROBE_B = """<mujoco><worldbody><body><freejoint/><geom size=".1"/></body>
<body pos="1 0 0"><joint type="ball"/><joint type="slide"/><geom size=".1"/></body>
</worldbody></mujoco>"""


def available() -> bool:
    """True if the compiled callback can run with this MuJoCo."""
    try:
        layout()
    except RuntimeError:
        return False
    return True


# ------------------------------------------------------------------------ the cfunc
@intrinsic
def _bits_to_float(typingctx, x):
    """Reinterpret int64 bits as float64."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], cgutils.ir.DoubleType())

    return sig, codegen


@intrinsic
def _float_to_bits(typingctx, x):
    """Reinterpret float64 bits as int64."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], cgutils.ir.IntType(64))

    return sig, codegen


# Pending writes of up to 64 joints live on the callback's stack: a heap allocation per
# call (numba's allocator, shared by MuJoCo's threads) measured slower than the step.
_STACK_NS = 64 * kernels.SI
_STACK_NSC = 64 * kernels.SF


def _stack_buffer(ty):
    @intrinsic
    def stack(typingctx, n):
        """A pointer to ``n`` (a literal) elements in the calling function's frame."""
        if not isinstance(n, types.IntegerLiteral):
            return None
        sig = types.CPointer(ty)(n)

        def codegen(context, builder, signature, args):
            lty = context.get_value_type(ty)
            return cgutils.alloca_once(builder, lty, size=n.literal_value)

        return sig, codegen

    return stack


_stack_i64 = _stack_buffer(types.int64)
_stack_f64 = _stack_buffer(types.float64)
# and those of up to 32 composite joints (their moved flags, hints, angles and rates)
_STACK_NG = 32
_STACK_NG3 = 3 * _STACK_NG
_STACK_WORK = hinge_kernels.GROUP_WORK
_STACK_NG6 = 6 * _STACK_NG
_STACK_PROJECT = hinge_kernels.PROJECT_STACK
# step 4's entries (groups and ball joints) kept on the stack
_STACK_TREE = 64
_STACK_TREE6 = 6 * _STACK_TREE


@numba.njit(cache=False, inline="always")
def _model_int(addr, wide):
    """The mjModel size field (``nq``, ``nv``) at ``addr``: 8 bytes wide or 4, as the
    checked layout says."""
    if wide:
        return numba.carray(as_pointer(addr, numba.int64), 1)[0]
    return numba.int64(numba.carray(as_pointer(addr, numba.int32), 1)[0])


@numba.njit(cache=False, inline="always")
def _hash_row(addr):
    """A well-mixed row of the hint table for an address (MjData are allocated at
    regular spacings, which a plain modulus would fold onto few rows)."""
    h = addr >> 4
    h = ((h >> 16) ^ h) * 0x45D9F3B
    h = ((h >> 16) ^ h) * 0x45D9F3B
    h = (h >> 16) ^ h
    return h & (HINT_ROWS - 1)


def _atomic_adder(ordering: str):
    """An intrinsic ``add(arr, i, j, v)``: ``arr[i, j] += v`` atomically, with LLVM's
    memory ``ordering``."""

    @intrinsic
    def add(typingctx, arr, i, j, v):
        sig = types.void(arr, i, j, v)

        def codegen(context, builder, signature, args):
            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1], args[2]])
            builder.atomic_rmw("add", ptr, args[3], ordering)
            return context.get_dummy_value()

        return sig, codegen

    return add


#: ``arr[i, j] += v`` atomically (MuJoCo's threads may count at once).
_atomic_add = _atomic_adder("monotonic")
#: The same, and in order with the loads and stores around it (a row's calls in flight).
_atomic_add_seq = _atomic_adder("seq_cst")


# ------------------------------------------------------------- the process's context
# What the callback reads that differs from process to process, in one int64 array at a
# fixed address for the process's life. Its address reaches the compiled code as the
# external symbol _CONTEXT_SYMBOL, which llvmlite's symbol table resolves when numba
# links the machine code (compiled or loaded from the disk cache); it never is a
# constant in the code itself.
C_REGISTRY, C_QPOS, C_QVEL, C_TIME = 0, 1, 2, 3
C_TIMESTEP, C_INTEGRATOR, C_NQ, C_NV, C_WIDE, C_RK4 = 4, 5, 6, 7, 8, 9
_NCTX = 16
# (kept through importlib.reload, which runs this module again in the same namespace: a
# callback installed before it goes on reading the array it was linked to, and the
# registry that array names stays alive with the dispatcher below)
_CONTEXT = globals().get("_CONTEXT")
if _CONTEXT is None:
    _CONTEXT = np.zeros(_NCTX, dtype=np.int64)
_CONTEXT_SYMBOL = "jointlimit_ccallback_context"
llvm_binding.add_symbol(_CONTEXT_SYMBOL, _CONTEXT.ctypes.data)


@intrinsic
def _context_address(typingctx):
    """The address of :data:`_CONTEXT` (the external symbol's, resolved at link time)."""
    sig = types.int64()

    def codegen(context, builder, signature, args):
        module = builder.module
        gv = module.globals.get(_CONTEXT_SYMBOL)
        if gv is None:
            gv = llvm_ir.GlobalVariable(module, llvm_ir.IntType(64), name=_CONTEXT_SYMBOL)
            gv.linkage = "external"
        return builder.ptrtoint(gv, llvm_ir.IntType(64))

    return sig, codegen


def _control(m, d):
    """The control callback (``mjfGeneric``: ``mjModel*``, ``mjData*``), compiled by
    :func:`_compiled_control`. Everything it reads that is particular to the process
    (the registry's address, MuJoCo's struct offsets) comes from :data:`_CONTEXT`, so
    that its machine code holds no address and numba can cache it on disk."""
    ctx = numba.carray(as_pointer(_context_address(), numba.int64), _NCTX)
    reg = numba.carray(as_pointer(ctx[C_REGISTRY], numba.int64), (MAX_ATTACHED, NR))
    maddr, daddr = address(m), address(d)
    for r in range(MAX_ATTACHED):
        if reg[r, R_MODEL] != maddr:
            continue
        # In flight from here: a block that ends clears R_MODEL, then waits for R_BUSY
        # to drain before it frees what the row points at (another thread may step
        # the model while it ends).
        _atomic_add_seq(reg, r, R_BUSY, 1)
        if reg[r, R_MODEL] == maddr:  # (still live)
            _serve(ctx, reg, r, maddr, daddr)
        _atomic_add_seq(reg, r, R_BUSY, -1)
        return
    # no registered model: count it where it has a registered one's sizes
    wide = ctx[C_WIDE] != 0
    nq, nv = _model_int(maddr + ctx[C_NQ], wide), _model_int(maddr + ctx[C_NV], wide)
    for r in range(MAX_ATTACHED):
        if reg[r, R_MODEL] == 0:
            continue
        _atomic_add_seq(reg, r, R_BUSY, 1)
        if reg[r, R_MODEL] != 0:
            desc = numba.carray(as_pointer(reg[r, R_DESC], numba.int64), kernels.ND)
            if nq == desc[kernels.D_NQ] and nv == desc[kernels.D_NV]:
                if reg[r, R_OTHER] == 0:
                    t = numba.carray(as_pointer(daddr + ctx[C_TIME], numba.float64), 1)[0]
                    reg[r, R_OTHER_T] = _float_to_bits(t)
                _atomic_add(reg, r, R_OTHER, 1)
        _atomic_add_seq(reg, r, R_BUSY, -1)


@numba.njit(cache=False)
def _serve(ctx, reg, r, maddr, daddr):
    """One call of :func:`_control` for the model of registry row ``r``."""
    o_qpos, o_qvel, o_time = ctx[C_QPOS], ctx[C_QVEL], ctx[C_TIME]
    o_step, o_integ = ctx[C_TIMESTEP], ctx[C_INTEGRATOR]
    o_nq, o_nv, wide, rk4 = ctx[C_NQ], ctx[C_NV], ctx[C_WIDE] != 0, ctx[C_RK4]
    t = numba.carray(as_pointer(daddr + o_time, numba.float64), 1)[0]
    if numba.carray(as_pointer(maddr + o_integ, numba.int32), 1)[0] == rk4:
        h = numba.carray(as_pointer(maddr + o_step, numba.float64), 1)[0]
        left = reg[r, R_PENDING]
        t0 = _bits_to_float(reg[r, R_T0])
        if reg[r, R_LAST_D] == daddr and left > 0:
            stage = t0 + h * 0.5 if left > 1 else t0 + h * 1.0
            if t == stage:
                reg[r, R_PENDING] = left - 1
                return
        reg[r, R_LAST_D], reg[r, R_PENDING] = daddr, 3
        reg[r, R_T0] = _float_to_bits(t)
    desc = numba.carray(as_pointer(reg[r, R_DESC], numba.int64), kernels.ND)
    nq, nv = _model_int(maddr + o_nq, wide), _model_int(maddr + o_nv, wide)
    if nq != desc[kernels.D_NQ] or nv != desc[kernels.D_NV]:
        if reg[r, R_ERR] == 0:  # never write through the limits' addresses
            reg[r, R_ERR] = ERR_MODEL_SIZE
            reg[r, R_ERR_T] = _float_to_bits(t)
        return
    fpar, ipar, wts, nbs = params_at(desc)
    qpos_p = numba.carray(as_pointer(daddr + o_qpos, numba.int64), 1)[0]
    qvel_p = numba.carray(as_pointer(daddr + o_qvel, numba.int64), 1)[0]
    qpos = numba.carray(as_pointer(qpos_p, numba.float64), (1, desc[kernels.D_NQ]))
    qvel = numba.carray(as_pointer(qvel_p, numba.float64), (1, desc[kernels.D_NV]))
    # Pending writes in this call's own arrays: MuJoCo may call from several
    # threads at once (rollout). The hints are shared: a stale one only costs
    # a scan of the map.
    ns = desc[kernels.D_NS]
    table = numba.carray(as_pointer(reg[r, R_HINTS], numba.int64), (HINT_ROWS, ns))
    hints = table[_hash_row(daddr) : _hash_row(daddr) + 1]
    nsc = desc[kernels.D_NSC]
    if ns <= _STACK_NS and nsc <= _STACK_NSC:  # on this call's stack
        state = numba.carray(_stack_i64(_STACK_NS), (1, ns))
        scratch = numba.carray(_stack_f64(_STACK_NSC), (1, nsc))
    else:
        state = np.empty((1, ns), dtype=np.int64)
        scratch = np.empty((1, nsc))
    state[0, :] = hints[0, :]
    # composite joints: checked and corrected first (nothing written), as
    # JointLimits.apply does (hinge_kernels.apply_all)
    # (the engine of the composite joints and of step 4: every governed
    # joint's velocity is projected in the mass matrix after the writes)
    gaddr = reg[r, R_GDESC]
    ng = nall = 0
    if gaddr != 0:
        gd = numba.carray(as_pointer(gaddr, numba.int64), hinge_kernels.GD)
        ng, nall = gd[hinge_kernels.G_NG], gd[hinge_kernels.G_NG] + gd[hinge_kernels.G_NB]
    if ng <= _STACK_NG:
        ghints = numba.carray(_stack_i64(_STACK_NG), (1, ng))
        gmoved = numba.carray(_stack_i64(_STACK_NG), (1, ng))
        out_q = numba.carray(_stack_f64(_STACK_NG3), (1, ng, 3))
        out_v = numba.carray(_stack_f64(_STACK_NG6), (1, ng, 2, 3))
    else:
        ghints = np.empty((1, ng), dtype=np.int64)
        gmoved = np.empty((1, ng), dtype=np.int64)
        out_q = np.empty((1, ng, 3))
        out_v = np.empty((1, ng, 2, 3))
    if ng > 0:
        gtable = numba.carray(as_pointer(reg[r, R_GHINTS], numba.int64), (HINT_ROWS, ng))
        grow = gtable[_hash_row(daddr) : _hash_row(daddr) + 1]
        ghints[0, :] = grow[0, :]
        gwork = numba.carray(_stack_f64(_STACK_WORK), _STACK_WORK)
        code = hinge_kernels.correct_groups_at(
            gaddr, qpos, qvel, ghints, gmoved, out_q, out_v, gwork
        )
        for i in range(ng):
            if grow[0, i] != ghints[0, i]:
                grow[0, i] = ghints[0, i]
        if code:
            if reg[r, R_ERR] == 0:
                reg[r, R_ERR] = hinge_kernels.GROUP_ERROR + code
                reg[r, R_ERR_T] = _float_to_bits(t)
            return
    moved = kernels.apply_kernel(qpos, qvel, fpar, ipar, wts, nbs, state, scratch)
    for i in range(kernels.S_HINT, ns, kernels.SI):
        if hints[0, i] != state[0, i]:  # (no write, no cache-line traffic)
            hints[0, i] = state[0, i]
    if gaddr != 0 and moved >= 0 and (ng > 0 or moved > 0):
        pwork = numba.carray(_stack_f64(_STACK_PROJECT), _STACK_PROJECT)
        if nall <= _STACK_TREE:
            rows = numba.carray(_stack_f64(_STACK_TREE6), (nall, 2, 3))
            allmoved = numba.carray(_stack_i64(_STACK_TREE), nall)
        else:
            rows = np.empty((nall, 2, 3))
            allmoved = np.empty(nall, dtype=np.int64)
        moved += hinge_kernels.write_groups_at(
            gaddr, reg[r, R_DESC], state, maddr, daddr, qpos, qvel, gmoved,
            out_q, out_v, pwork, rows, allmoved,
        )  # fmt: skip
    if moved > 0:
        _atomic_add(reg, r, R_COUNT, moved)
    elif moved < 0 and reg[r, R_ERR] == 0:
        reg[r, R_ERR] = -moved
        reg[r, R_ERR_T] = _float_to_bits(t)


_CFUNC = globals().get("_CFUNC")  # (kept through a reload, as _CONTEXT)


def _compiled_control():
    """:func:`_control` as a C function (compiled on first use, or loaded from numba's
    disk cache: 0.2-0.5 s instead of tens of seconds)."""
    global _CFUNC
    if _CFUNC is None:
        _CFUNC = numba.cfunc(types.void(types.voidptr, types.voidptr), cache=True)(_control)
    return _CFUNC


class _Compiled:
    """The registry and the cfunc (built on first use: compiled by numba, 30-40 s, or
    loaded from its disk cache)."""

    def __init__(self):
        off = layout()
        self.registry = np.zeros((MAX_ATTACHED, NR), dtype=np.int64)
        self.limits: list = [None] * MAX_ATTACHED
        self.tables: list = [None] * MAX_ATTACHED
        self._stuck: list = []  # what rows with a call stuck in flight point at
        self.installed = False
        context = np.zeros(_NCTX, dtype=np.int64)
        context[C_REGISTRY] = self.registry.ctypes.data
        context[C_QPOS], context[C_QVEL], context[C_TIME] = off["qpos"], off["qvel"], off["time"]
        context[C_TIMESTEP], context[C_INTEGRATOR] = off["timestep"], off["integrator"]
        context[C_NQ], context[C_NV] = off["nq"], off["nv"]
        context[C_WIDE], context[C_RK4] = off["size_bytes"] == 8, _RK4
        _CONTEXT[:] = context  # (before the callback can run: it is installed by add)
        self.cfunc = _compiled_control()

    def add(self, limits) -> int:
        """Register ``limits``; install the callback if it is the first. Returns the row."""
        key = limits.model._address
        rows = [r for r in range(MAX_ATTACHED) if self.limits[r] is not None]
        if any(self.limits[r] is limits for r in rows):
            raise AttachError(
                "these limits are already attached with compiled=True: nested "
                "attached(compiled=True) blocks of the same limits are refused (keep "
                "the outer block open instead)"
            )
        desc = limits._descriptor
        if (desc[kernels.D_NQ], desc[kernels.D_NV]) != (limits.model.nq, limits.model.nv):
            raise RuntimeError("the limits' kernel descriptor does not match their model")
        if any(self.registry[r, R_MODEL] == key for r in rows):
            raise AttachError(
                "another JointLimits is already attached to this model; "
                "combine the joints into one JointLimits"
            )
        current = mujoco.get_mjcb_control()
        if not self.installed and current is not None:
            raise AttachError(
                f"a control callback is already installed ({current!r}); the compiled "
                "callback cannot chain it: use attached() without compiled=True"
            )
        if self.installed and current is not self.cfunc.ctypes:  # would run uncorrected
            raise AttachError(
                "the control callback was replaced inside an open attached(compiled=True) "
                f"block (it is now {current!r}), so these limits would not be applied"
            )
        free = [r for r in range(MAX_ATTACHED) if self.limits[r] is None]
        if not free:
            raise AttachError(f"the compiled callback serves at most {MAX_ATTACHED} models")
        r = free[0]
        hints = np.full((HINT_ROWS, limits._state[0].shape[1]), -1, dtype=np.int64)
        groups = None
        if limits.composites:
            from . import composite

            groups = composite._engine(limits)
            if groups is None:
                raise RuntimeError("the limits' composite joints have no compiled engine")
            ghints = np.full((HINT_ROWS, len(limits.composites)), -1, dtype=np.int64)
        elif limits._ball_tree is not None:
            groups = limits._ball_tree  # step 4 of the ball joints (an engine of no groups)
            ghints = np.full((HINT_ROWS, 0), -1, dtype=np.int64)
        self.tables[r] = (hints, groups, ghints if groups else None)  # alive while registered
        self.registry[r, :] = 0
        self.registry[r, R_DESC] = limits._descriptor_addr
        self.registry[r, R_HINTS] = hints.ctypes.data
        if groups is not None:
            self.registry[r, R_GDESC] = groups.descriptor_addr
            self.registry[r, R_GHINTS] = ghints.ctypes.data
        self.registry[r, R_MODEL] = key  # last: the row goes live with it
        self.limits[r] = limits
        if not self.installed:
            mujoco.set_mjcb_control(self.cfunc.ctypes)
            self.installed = True
        return r

    def remove(self, r: int) -> tuple[int, int, float, int, float, str | None]:
        """Unregister row ``r``: ``(corrections, error code, error time, calls for
        another model of its sizes, the first such call's time, what replaced the
        callback meanwhile or None)``."""
        self.registry[r, R_MODEL] = 0  # first: the row goes dead with it
        if not self._drained(r):  # a call stuck in flight: keep all it may read, for good
            self._stuck.append((self.limits[r], self.tables[r]))
            row = self.registry[r].copy()
            self.limits[r] = _STUCK  # (never reused)
        else:
            row = self.registry[r].copy()
            self.registry[r, :] = 0
            self.limits[r] = None
        self.tables[r] = None
        current = mujoco.get_mjcb_control()
        replaced = None if not self.installed or current is self.cfunc.ctypes else repr(current)
        if all(x is None or x is _STUCK for x in self.limits) and self.installed:
            # (a callback the user installed inside the block stays: only ours goes)
            if replaced is None:
                mujoco.set_mjcb_control(None)
            self.installed = False
        t, t_other = (float(x) for x in row[[R_ERR_T, R_OTHER_T]].view(np.float64))
        return int(row[R_COUNT]), int(row[R_ERR]), t, int(row[R_OTHER]), t_other, replaced

    def _drained(self, r: int, wait_s: float = 5.0) -> bool:
        """Wait for the calls in flight on row ``r`` (another thread stepping the model
        while its block ends) to leave; False if some are still there after ``wait_s``."""
        time.sleep(0)  # (handing the GIL over fences: the cleared row is seen before R_BUSY)
        deadline = time.monotonic() + wait_s
        while self.registry[r, R_BUSY] != 0:
            if time.monotonic() > deadline:
                return False
            time.sleep(1e-5)
        return True

    def counts(self, r: int) -> int:
        return int(self.registry[r, R_COUNT])


#: Holds a registry row whose last call never left (see :meth:`_Compiled._drained`).
_STUCK = object()

_COMPILED: _Compiled | None = globals().get("_COMPILED")  # (kept through a reload)


def dispatcher() -> _Compiled:
    """The process's compiled dispatcher (built, and its cfunc compiled, on first use).

    Raises:
        RuntimeError: see :func:`layout`.
    """
    global _COMPILED
    if _COMPILED is None:
        _COMPILED = _Compiled()
    return _COMPILED
