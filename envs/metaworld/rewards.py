"""Meta-World's reward shaping helpers as pure jax.numpy functions.

The same definitions as `metaworld.utils.reward_utils` (dm_control's `tolerance` family)
and `SawyerXYZEnv._gripper_caging_reward`, vectorisable and differentiable; the parity
tests compare them with the originals.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

DEFAULT_VALUE_AT_MARGIN = 0.1


def _sigmoid(x, value_at_1: float, kind: str):
    if kind == "gaussian":
        scale = np.sqrt(-2 * np.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if kind == "hyperbolic":
        return 1 / jnp.cosh(x * np.arccosh(1 / value_at_1))
    if kind == "long_tail":
        scale = np.sqrt(1 / value_at_1 - 1)
        return 1 / ((x * scale) ** 2 + 1)
    if kind == "reciprocal":
        return 1 / (jnp.abs(x) * (1 / value_at_1 - 1) + 1)
    if kind == "cosine":
        sx = x * (np.arccos(2 * value_at_1 - 1) / np.pi)
        return jnp.where(jnp.abs(sx) < 1, (1 + jnp.cos(np.pi * sx)) / 2, 0.0)
    if kind == "linear":
        sx = x * (1 - value_at_1)
        return jnp.where(jnp.abs(sx) < 1, 1 - sx, 0.0)
    if kind == "quadratic":
        sx = x * np.sqrt(1 - value_at_1)
        return jnp.where(jnp.abs(sx) < 1, 1 - sx**2, 0.0)
    if kind == "tanh_squared":
        return 1 - jnp.tanh(x * np.arctanh(np.sqrt(1 - value_at_1))) ** 2
    raise ValueError(f"unknown sigmoid {kind!r}")


def tolerance(x, bounds=(0.0, 0.0), margin=0.0, sigmoid="gaussian", value_at_margin=DEFAULT_VALUE_AT_MARGIN):
    """1 inside [lower, upper], falling off with the distance outside it scaled by margin."""
    lower, upper = bounds
    in_bounds = (lower <= x) & (x <= upper)
    margin = jnp.asarray(margin)
    safe = jnp.where(margin == 0, 1.0, margin)
    d = jnp.where(x < lower, lower - x, x - upper) / safe
    if sigmoid in ("cosine", "linear", "quadratic") or value_at_margin != 0:
        outside = _sigmoid(d, value_at_margin, sigmoid)
    else:  # upstream only accepts this with margin 0, where the sigmoid is never used
        outside = jnp.zeros_like(d)
    value_margin = jnp.where(in_bounds, 1.0, outside)
    return jnp.where(margin == 0, jnp.where(in_bounds, 1.0, 0.0), value_margin)


def inverse_tolerance(x, bounds=(0.0, 0.0), margin=0.0, sigmoid="reciprocal"):
    return 1 - tolerance(x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=0)


def hamacher_product(a, b):
    """The Hamacher t-norm a*b / (a + b - a*b), 0 where both are 0."""
    denom = a + b - a * b
    return jnp.where(denom > 0, a * b / jnp.where(denom > 0, denom, 1.0), 0.0)


def gripper_caging_reward(
    v,
    c,
    action,
    obj_pos,
    obj_radius,
    pad_success_thresh,
    object_reach_radius,
    xz_thresh,
    desired_gripper_effort=1.0,
    high_density=False,
    medium_density=False,
):
    """SawyerXYZEnv._gripper_caging_reward: the pads straddle the object in y, the tool
    centre is near it in x-z, and the gripper closes once caged.

    v: the View; c: the episode constants (obj_init_pos, init_tcp)."""
    if high_density and medium_density:
        raise ValueError("Can only be either high_density or medium_density")
    obj_init = c["obj_init_pos"]
    left_pad, right_pad = v.body_pos("leftpad"), v.body_pos("rightpad")
    pad_y = jnp.stack([left_pad[1], right_pad[1]])
    pad_to_obj = jnp.abs(pad_y - obj_pos[1])
    pad_to_objinit = jnp.abs(pad_y - obj_init[1])
    caging_margin = jnp.abs(pad_to_objinit - pad_success_thresh)
    caging_lr = [
        tolerance(pad_to_obj[i], bounds=(obj_radius, pad_success_thresh), margin=caging_margin[i], sigmoid="long_tail")
        for i in range(2)
    ]
    caging_y = hamacher_product(*caging_lr)

    tcp = v.tcp_center
    xz = jnp.array([0, 2])
    xz_margin = jnp.linalg.norm(obj_init[xz] - c["init_tcp"][xz]) - xz_thresh
    caging_xz = tolerance(
        jnp.linalg.norm(tcp[xz] - obj_pos[xz]), bounds=(0, xz_thresh), margin=xz_margin, sigmoid="long_tail"
    )

    gripper_closed = jnp.minimum(jnp.maximum(0, action[-1]), desired_gripper_effort) / desired_gripper_effort
    caging = hamacher_product(caging_y, caging_xz)
    gripping = jnp.where(caging > 0.97, gripper_closed, 0.0)
    out = hamacher_product(caging, gripping)
    if high_density:
        out = (out + caging) / 2
    if medium_density:
        tcp_to_obj = jnp.linalg.norm(obj_pos - tcp)
        tcp_to_obj_init = jnp.linalg.norm(obj_init - c["init_tcp"])
        reach_margin = jnp.abs(tcp_to_obj_init - object_reach_radius)
        reach = tolerance(tcp_to_obj, bounds=(0, object_reach_radius), margin=reach_margin, sigmoid="long_tail")
        out = (out + reach) / 2
    return out


def quat_from_xmat(m):
    """Rotation matrix [3, 3] -> quaternion (x, y, z, w), the same branch choice and
    normalisation as scipy's Rotation.from_matrix(m).as_quat() (several tasks observe it)."""
    m = jnp.asarray(m)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    decision = jnp.stack([m[0, 0], m[1, 1], m[2, 2], tr])
    choice = jnp.argmax(decision)

    def off_axis(i):
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [None] * 4
        q[i] = 1 - tr + 2 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
        return jnp.stack(q)

    on_trace = jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1 + tr])
    q = jnp.select([choice == 0, choice == 1, choice == 2], [off_axis(0), off_axis(1), off_axis(2)], on_trace)
    return q / jnp.linalg.norm(q)
