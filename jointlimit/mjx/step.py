"""``mjx.step`` followed by the joint limit, for batched rollouts.

``mujoco.mjx`` is imported on first use (after :func:`check_versions`), never at import
time, so the limiter itself works without ``mujoco-mjx``.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import io
import re

import numpy as np

from ..errors import Error
from .limits import LimitParams, MJXLimitError, check_world_axis, limit

__all__ = ["MIN_MJX", "MJXUnavailableError", "check_versions", "limited_step", "unlimited_step"]

#: The oldest mujoco-mjx this subpackage is tested with (the ``[mjx]`` extra's floor).
MIN_MJX = "3.17"


class MJXUnavailableError(Error, ImportError):
    """``mujoco-mjx`` is missing, too old, or does not go with the installed ``mujoco``."""


def _version_tuple(text: str) -> tuple[int, ...]:
    """The leading numeric release of a version string: ``"3.17.0.dev0"`` -> (3, 17, 0)."""
    m = re.match(r"\s*(\d+(?:\.\d+)*)", text)
    if not m:
        raise MJXUnavailableError(f"cannot read the version {text!r}")
    return tuple(int(p) for p in m.group(1).split("."))


def _mujoco_floor(requires) -> str | None:
    """The ``mujoco>=X`` floor among a distribution's requirements (no extra marker)."""
    for req in requires or ():
        head = req.split(";")[0].replace(" ", "")
        m = re.fullmatch(r"mujoco(?:\[[^\]]*\])?((?:[<>=!~]=?[^,]+,?)*)", head)
        if m:
            floor = re.search(r">=([^,]+)", m.group(1))
            return floor.group(1) if floor else None
    return None


def _items(v) -> list:
    """``v``'s items, or ``[v]`` where it has none (a number): for the type checks."""
    try:
        return list(v)
    except TypeError:
        return [v]


def check_versions(mjx_version=None, mujoco_version=None, requires=None) -> tuple[str, str]:
    """Check that ``mujoco-mjx`` is installed, at least :data:`MIN_MJX`, and that the
    installed ``mujoco`` satisfies the ``mujoco>=`` floor that ``mujoco-mjx`` declares.

    The arguments replace what is read from the installed distributions (for tests).

    Returns:
        ``(mujoco version, mujoco-mjx version)``.

    Raises:
        MJXUnavailableError: with what to install.
        MJXLimitError: an argument of the wrong type.
    """
    for name, v in (("mjx_version", mjx_version), ("mujoco_version", mujoco_version)):
        if v is not None and not isinstance(v, str):
            raise MJXLimitError(f"check_versions: {name} must be a version string; got {v!r:.60}")
    if requires is not None and (
        isinstance(requires, str) or not all(isinstance(r, str) for r in _items(requires))
    ):
        raise MJXLimitError(
            f"check_versions: requires must be a list of requirement strings; got {requires!r:.60}"
        )
    hint = "pip install 'jointlimit[mjx]'"
    if mjx_version is None:
        try:
            dist = importlib.metadata.distribution("mujoco-mjx")
        except importlib.metadata.PackageNotFoundError:
            raise MJXUnavailableError(
                f"jointlimit.mjx's simulation step needs mujoco-mjx, which is not installed: {hint}"
            ) from None
        mjx_version, requires = dist.version, dist.requires
    if mujoco_version is None:
        try:
            mujoco_version = importlib.metadata.version("mujoco")
        except importlib.metadata.PackageNotFoundError:
            raise MJXUnavailableError("mujoco is not installed: pip install mujoco") from None
    if _version_tuple(mjx_version) < _version_tuple(MIN_MJX):
        raise MJXUnavailableError(
            f"mujoco-mjx {mjx_version} is older than {MIN_MJX}, the oldest jointlimit.mjx "
            f"supports: {hint}"
        )
    floor = _mujoco_floor(requires)
    if floor is not None and _version_tuple(mujoco_version) < _version_tuple(floor):
        raise MJXUnavailableError(
            f"mujoco-mjx {mjx_version} needs mujoco>={floor}, but mujoco {mujoco_version} is "
            f"installed: install matching versions (pip install 'mujoco>={floor}')"
        )
    return mujoco_version, mjx_version


@functools.lru_cache(maxsize=1)
def _mjx():
    """``mujoco.mjx``, imported once after the version check. (Its optional Warp
    backend prints a line when Warp is missing; that line is kept out of the output.)"""
    check_versions()
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            from mujoco import mjx
        except ImportError as exc:
            raise MJXUnavailableError(f"importing mujoco.mjx failed: {exc}") from exc
    return mjx


def _device_model(model):
    mjx = _mjx()
    import mujoco

    if isinstance(model, mujoco.MjModel):
        try:
            return mjx.put_model(model)
        except Exception as exc:  # an incompatible pair shows here first
            raise MJXUnavailableError(
                f"mujoco.mjx could not take this model ({type(exc).__name__}: {exc}); "
                "check that mujoco and mujoco-mjx go together (check_versions())"
            ) from exc
    if isinstance(model, mjx.Model):
        return model
    raise MJXLimitError(f"model must be a mujoco.MjModel or mjx.Model; got {type(model).__name__}")


def _data_layout(mjx, mx):
    """``(treedef, shapes)`` of one world's ``mjx.Data`` of ``mx`` (abstract: nothing is
    computed), which :func:`_with_ctrl` holds a batch to."""
    import jax

    leaves, tree = jax.tree_util.tree_flatten(jax.eval_shape(mjx.make_data, mx))
    return tree, [tuple(x.shape) for x in leaves]


def _with_ctrl(mjx, data, ctrl, nq: int, layout):
    """``data`` (checked: a batch of ``mjx.Data`` with a leading world axis, every field
    of the model's own shape, ``layout`` (:func:`_data_layout`)) with
    ``ctrl`` (checked: ``data.ctrl``'s shape) in place, for the step functions. Shapes
    are static, so under ``jit`` or ``scan`` this runs once, at trace time."""
    import jax

    if not isinstance(data, mjx.Data):
        raise MJXLimitError(
            f"step takes a batch of mjx.Data (jax.vmap of mjx.make_data or mjx.put_data); "
            f"got {type(data).__name__}"
        )
    if data.qpos.ndim != 2 or data.qpos.shape[-1] != nq:
        raise MJXLimitError(
            f"step takes mjx.Data with a leading world axis, qpos (worlds, {nq}); got qpos "
            f"of shape {tuple(data.qpos.shape)} (batch one world with "
            "jax.tree.map(lambda x: x[None], data))"
        )
    tree, shapes = layout
    fields, got_tree = jax.tree_util.tree_flatten_with_path(data)
    if got_tree != tree:
        raise MJXLimitError(
            "step takes mjx.Data of the step's model; got mjx.Data whose fields differ "
            "from it (another model's, or another backend's)"
        )
    worlds = int(data.qpos.shape[0])
    for (path, x), want in zip(fields, shapes, strict=True):
        if tuple(getattr(x, "shape", ())) != (worlds, *want):
            raise MJXLimitError(
                f"step takes mjx.Data of the step's model with a leading world axis on "
                f"every field: data{jax.tree_util.keystr(path)} has shape "
                f"{tuple(getattr(x, 'shape', ()))}, expected {(worlds, *want)} (mjx.Data "
                "of another model, or a field left unbatched)"
            )
    if ctrl is None:
        return data
    shape = getattr(ctrl, "shape", None)
    if shape is None or tuple(shape) != tuple(data.ctrl.shape):
        raise MJXLimitError(
            f"ctrl must have the shape of data.ctrl, {tuple(data.ctrl.shape)}; got "
            f"{type(ctrl).__name__ if shape is None else tuple(shape)}"
        )
    return data.replace(ctrl=ctrl)


def unlimited_step(model):
    """``step(data, ctrl=None) -> data``: ``mjx.step`` over batched ``mjx.Data`` (a
    leading world axis on every field), the reference :func:`limited_step` is measured
    against."""
    import jax

    mx = _device_model(model)
    mjx = _mjx()
    batched = jax.vmap(lambda d: mjx.step(mx, d))
    layout = _data_layout(mjx, mx)

    def step(data, ctrl=None):
        return batched(_with_ctrl(mjx, data, ctrl, int(mx.nq), layout))

    return step


def _check_layout(mx, params: LimitParams) -> None:
    """Each governed joint is a ball joint of ``mx`` at the addresses the params read
    (sizes alone let a model with its joints in another order through)."""
    import numpy as np

    types = np.asarray(mx.jnt_type)
    qadr, vadr = np.asarray(mx.jnt_qposadr), np.asarray(mx.jnt_dofadr)
    for jp in params.joints:
        here = (types == 1) & (qadr == jp.qadr) & (vadr == jp.vadr)  # mjJNT_BALL
        if not here.any():
            raise MJXLimitError(
                f"limiter_params govern ball joint {jp.name!r} at qpos {jp.qadr}, qvel "
                f"{jp.vadr}; this model has no ball joint there (params of another model?)"
            )


def _check_worlds(params: LimitParams, qpos) -> None:
    """``per_world`` params hold one row per world of the batched ``qpos (W, nq)`` (the
    shapes are static: checked when the step is traced)."""
    shape = tuple(getattr(qpos, "shape", ()))
    if len(shape) != 2:
        raise MJXLimitError(
            f"per_world=True needs batched data, qpos of shape (worlds, nq); got {shape}"
        )
    for jp in params.joints:
        rows = int(jp.p.shape[0])
        if rows != shape[0]:
            raise MJXLimitError(
                f"per_world params were stacked for {rows} worlds; the data holds "
                f"{shape[0]} (jointlimit.mjx.stack_params takes one params per world)"
            )


def limited_step(model, limiter_params: LimitParams, *, per_world: bool = False, forward=False):
    """``step(data, ctrl=None) -> (data, info)``: ``mjx.step`` over batched ``mjx.Data``,
    then :func:`~jointlimit.mjx.limit` on every world's ``qpos``/``qvel``.

    Jit it, or scan it: ``jax.lax.scan(lambda d, u: step(d, u), data, ctrls)``.

    The limit corrects the state after the step, as ``JointLimits.apply`` does after
    ``mj_step``: derived quantities (``xpos``, contacts, sensors) describe the state
    before the correction until the next step, unless ``forward=True`` runs
    ``mjx.forward`` after it (at about the cost of another step).

    Args:
        model: a ``mujoco.MjModel`` (put on the device here) or an ``mjx.Model``.
        limiter_params: from :func:`~jointlimit.mjx.limit_params`, for the same model.
        per_world: the params' leaves carry a leading world axis
            (:func:`~jointlimit.mjx.stack_params`); the limit is then vmapped over worlds,
            where a map's whole-map fallback is computed for every step (see
            :mod:`jointlimit.mjx.limits`).
        forward: run ``mjx.forward`` after the correction.

    Raises:
        MJXUnavailableError: mujoco-mjx missing or not matching mujoco.
        MJXLimitError: params for another model (sizes, or its ball joints elsewhere), or
            params with (without) a world axis without (with) ``per_world``; ``step``
            raises it where ``per_world`` params were stacked for another number of
            worlds than the data holds.
    """
    import jax

    if not isinstance(limiter_params, LimitParams):
        raise MJXLimitError(
            f"limiter_params must be a LimitParams (jointlimit.mjx.limit_params); "
            f"got {type(limiter_params).__name__}"
        )
    for name, flag in (("per_world", per_world), ("forward", forward)):
        if not isinstance(flag, bool | np.bool_):  # bool("no") is True
            raise MJXLimitError(f"{name} must be True or False; got {flag!r}")
    mx = _device_model(model)
    if (int(mx.nq), int(mx.nv)) != (limiter_params.nq, limiter_params.nv):
        raise MJXLimitError(
            f"limiter_params were made for a model with nq={limiter_params.nq}, "
            f"nv={limiter_params.nv}; this model has nq={mx.nq}, nv={mx.nv}"
        )
    _check_layout(mx, limiter_params)
    check_world_axis(
        limiter_params, per_world, "pass per_world=True", "(jointlimit.mjx.stack_params([...]))"
    )
    mjx = _mjx()
    layout = _data_layout(mjx, mx)
    physics = jax.vmap(lambda d: mjx.step(mx, d))
    refresh = jax.vmap(lambda d: mjx.forward(mx, d))
    apply = jax.vmap(limit) if per_world else limit

    def step(data, ctrl=None):
        if per_world:
            _check_worlds(limiter_params, getattr(data, "qpos", None))
        data = physics(_with_ctrl(mjx, data, ctrl, limiter_params.nq, layout))
        qpos, qvel, info = apply(limiter_params, data.qpos, data.qvel)
        data = data.replace(qpos=qpos, qvel=qvel)
        if forward:
            data = refresh(data)
        return data, info

    return step
