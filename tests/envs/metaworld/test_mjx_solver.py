"""mjx_solver: MJX's elliptic-cone Newton Hessian without the dense nefc x nefc matrix must
give upstream's result (same sum, another order) and be what MjxEnv's traces use (installed
by its construction: test_make.py checks that an import alone does not)."""

import mujoco
import numpy as np
import pytest

jax = pytest.importorskip("jax")
mjx = pytest.importorskip("mujoco.mjx")

import jax.numpy as jnp  # noqa: E402
from mujoco.mjx._src import solver as upstream  # noqa: E402

from envs.metaworld import mjx_solver  # noqa: E402
from envs.metaworld.mjx_backend import MjxEnv  # noqa: E402


def _settled(task: str, steps: int = 20, **options):
    """(mjx model, mjx data with constraints, solver context) of a task's adapted model after
    `steps` MuJoCo C steps from its XML pose (objects resting on the table: live contacts)."""
    env = MjxEnv(task, 1, **options)
    d = mujoco.MjData(env.model)
    mujoco.mj_resetData(env.model, d)
    for _ in range(steps):
        mujoco.mj_step(env.model, d)
    mujoco.mj_forward(env.model, d)
    dx = mjx.put_data(env.model, d)
    ctx = jax.jit(lambda d: upstream._Context.create(env.mx, d))(dx)
    return env.mx, dx, ctx


@pytest.fixture(scope="module")
def pick_place():
    return _settled("pick-place-v3")


def _both(m, d, ctx):
    a = jax.jit(lambda d, c: mjx_solver.ORIGINAL_UPDATE_GRADIENT(m, d, c))(d, ctx)
    b = jax.jit(lambda d, c: mjx_solver.update_gradient(m, d, c))(d, ctx)
    return a, b


def test_same_newton_step_as_upstream(pick_place):
    m, d, ctx = pick_place
    assert int(ctx.active.sum()) > 0  # the puck rests on the table: live contact rows
    a, b = _both(m, d, ctx)
    np.testing.assert_allclose(np.asarray(b.grad), np.asarray(a.grad), rtol=0, atol=0)
    scale = float(jnp.abs(a.Mgrad).max())
    assert scale > 0
    np.testing.assert_allclose(np.asarray(b.Mgrad), np.asarray(a.Mgrad), rtol=0, atol=1e-5 * scale)


def test_same_step_with_every_cone_block_live(pick_place):
    """At rest no contact is in the cone's middle zone (its Hessian block is zero), so give every
    one of the 180 contact slots a random symmetric PSD block and a random active set: the sum
    over blocks must still match upstream's dense matrix."""
    m, d, ctx = pick_place
    rng = np.random.default_rng(0)
    b = rng.normal(size=ctx.h.shape).astype(np.float32)
    h = np.einsum("cij,ckj->cik", b, b) * 1e-2
    active = rng.random(ctx.active.shape) < 0.5
    ctx = ctx.replace(h=jnp.asarray(h), active=jnp.asarray(active))
    a, got = _both(m, d, ctx)
    scale = float(jnp.abs(a.Mgrad).max())
    np.testing.assert_allclose(np.asarray(got.Mgrad), np.asarray(a.Mgrad), rtol=0, atol=1e-4 * scale)
    # and the Hessian itself against the dense construction, written out here
    j, dim, adr = np.asarray(d.efc_J, np.float64), np.asarray(d.contact.dim), np.asarray(d.contact.efc_address)
    cm = np.diag(np.asarray(d.efc_D, np.float64) * active)
    for i, (k, a0) in enumerate(zip(dim[dim > 1], adr[dim > 1])):
        cm[a0 : a0 + k, a0 : a0 + k] += h[i, :k, :k]
    want = j.T @ cm @ j
    got_h = np.asarray(jax.jit(mjx_solver.cone_hessian_sum)(d, ctx), np.float64)
    np.testing.assert_allclose(got_h, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_other_cones_go_to_upstream():
    m, d, ctx = _settled("reach-v3", steps=2, cone="pyramidal")
    assert not hasattr(ctx, "h") or np.ndim(ctx.h) == 0  # no cone blocks for pyramidal cones
    a, b = _both(m, d, ctx)
    np.testing.assert_array_equal(np.asarray(b.Mgrad), np.asarray(a.Mgrad))


def test_installed_by_an_mjx_env_and_can_be_turned_off(monkeypatch):
    assert mujoco.__version__ == mjx_solver.WRITTEN_FOR  # the pinned mujoco-mjx
    env = MjxEnv("reach-v3", 1)
    assert upstream._update_gradient is mjx_solver.update_gradient and env.batched_elliptic_hessian
    monkeypatch.setenv("DM_JAX_MJX_DENSE_ELLIPTIC", "1")
    try:
        assert mjx_solver.install() is False
        assert upstream._update_gradient is mjx_solver.ORIGINAL_UPDATE_GRADIENT
    finally:
        monkeypatch.delenv("DM_JAX_MJX_DENSE_ELLIPTIC")
        assert mjx_solver.install() is True
    assert upstream._update_gradient is mjx_solver.update_gradient
