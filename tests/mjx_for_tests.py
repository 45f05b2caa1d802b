"""What the MJX test modules share: a chain of ball joints, and the numba engine and the
JAX limiter run side by side on the same states."""

import numpy as np


def ball_chain_xml(n: int) -> str:
    """A slide joint (so that the balls' addresses are not 0), then ``n`` ball joints in
    a chain."""
    body = ""
    for i in reversed(range(n)):
        body = (
            f'<body name="l{i}" pos="0 0 -0.1"><joint name="b{i}" type="ball"/>'
            f'<geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.1" mass="0.1"/>{body}</body>'
        )
    return (
        '<mujoco><worldbody><body name="base"><joint name="slide" type="slide"/>'
        f'<geom size="0.05" mass="1"/>{body}</body></worldbody></mujoco>'
    )


def numba_answers(limits, qpos, qvel):
    """``(qpos, qvel, moved)``: the numba engine's ``apply_batch`` on copies."""
    qn, vn = qpos.copy(), qvel.copy()
    moved = limits.apply_batch(qn, vn)
    return qn, vn, moved


def float32_answers(limits, qpos, qvel):
    """Both engines on the same float32 numbers: the states rounded to float32, the
    numba engine's answers on them, and the jitted JAX limiter's (float32, checked) as
    float64: ``(qpos, qvel, qn, vn, moved, qj, vj, info)``."""
    import jax
    import jax.numpy as jnp

    from jointlimit.mjx import limit, limit_params

    qpos = qpos.astype(np.float32).astype(np.float64)
    qvel = qvel.astype(np.float32).astype(np.float64)
    qn, vn, moved = numba_answers(limits, qpos, qvel)
    qj, vj, info = jax.jit(limit)(limit_params(limits), jnp.asarray(qpos), jnp.asarray(qvel))
    assert qj.dtype == jnp.float32
    return qpos, qvel, qn, vn, moved, np.asarray(qj, np.float64), np.asarray(vj, np.float64), info
