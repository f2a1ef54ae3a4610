"""MJX's Newton step for elliptic friction cones without the dense constraint-space matrix.

Meta-World's models use elliptic cones and the Newton solver. In mujoco-mjx 3.3.0,
`solver._update_gradient` then builds, per env and per Newton iteration, a dense
nefc x nefc matrix C = diag(efc_D * active) plus each contact's cone Hessian block, the
blocks added one contact at a time (a Python loop, unrolled at trace time into one
dynamic-update-slice per contact: 180 for pick-place), and forms H = J' C J. For
pick-place (nefc 711) that is a 2 MB matrix per env: at 65,536 envs the program asked for
123 GiB and did not compile on an 80 GB H100 (2026-12-13), and the per-contact updates are
a long chain of small kernels in every solver iteration.

The same H, summed differently:

    H = J' diag(efc_D * active) J + sum over cone contacts c of J_c' H_c J_c

with J_c the contact's condim rows of J (gathered with static indices, one gather per
distinct condim) and H_c its cone Hessian block: two einsums instead of the dense matrix
and the loop. Everything else (the Cholesky solve, the gradient) is as upstream. It is
the same sum in another order, so results agree to float rounding
(tests/envs/metaworld/test_mjx_solver.py compares both on Meta-World states).

`install()` swaps it in for `mujoco.mjx._src.solver._update_gradient` (looked up at trace
time by `solver.solve`), only for the mujoco-mjx version it was written against, and only
for Newton + elliptic models (anything else goes to the original). Importing this module
changes nothing: MjxEnv's construction (so `envs.metaworld.make(..., backend="mjx")`) calls
`install()`, which may be called any number of times; set DM_JAX_MJX_DENSE_ELLIPTIC=1 to
keep upstream's function.
"""

from __future__ import annotations

import logging
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco.mjx._src import solver as _solver
from mujoco.mjx._src import support
from mujoco.mjx._src.types import ConeType, SolverType

WRITTEN_FOR = "3.3.0"  # the mujoco-mjx release whose _update_gradient this mirrors
ORIGINAL_UPDATE_GRADIENT = _solver._update_gradient
_log = logging.getLogger(__name__)
_warned_version = False  # a mismatched mujoco-mjx is reported once, not at every env's construction


def cone_hessian_sum(d, ctx) -> jax.Array:
    """J' diag(efc_D * active) J + sum_c J_c' H_c J_c: [nv, nv] (upstream's J' C J)."""
    j = d.efc_J
    h = (j.T * (d.efc_D * ctx.active)) @ j
    mask = np.asarray(d.contact.dim) > 1  # static, as upstream's loop needs them to be
    dim = np.asarray(d.contact.dim)[mask]
    addr = np.asarray(d.contact.efc_address)[mask]
    for k in np.unique(dim).tolist():
        sel = np.flatnonzero(dim == k)  # which cone contacts (ctx.h's rows)
        rows = addr[sel][:, None] + np.arange(k)  # [n, k] their rows of J
        jc = j[rows]  # [n, k, nv]
        hc = ctx.h[sel, :k, :k]  # [n, k, k]
        h = h + jnp.einsum("cin,cim->nm", jc, jnp.einsum("cij,cjm->cim", hc, jc))
    return h


def update_gradient(m, d, ctx):
    """solver._update_gradient with cone_hessian_sum for Newton + elliptic cones."""
    if not (m.opt.solver == SolverType.NEWTON and m.opt.cone == ConeType.ELLIPTIC):
        return ORIGINAL_UPDATE_GRADIENT(m, d, ctx)
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    h = support.full_m(m, d) + cone_hessian_sum(d, ctx)
    mgrad = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h), grad)
    return ctx.replace(grad=grad, Mgrad=mgrad)


def install() -> bool:
    """Use update_gradient in MJX's solver (from the next trace on); idempotent. Returns
    whether it is on."""
    global _warned_version
    if os.environ.get("DM_JAX_MJX_DENSE_ELLIPTIC", "") not in ("", "0"):
        _solver._update_gradient = ORIGINAL_UPDATE_GRADIENT
        return False
    if mujoco.__version__ != WRITTEN_FOR:
        if not _warned_version:
            _log.warning(
                "mujoco %s: MJX's dense elliptic-cone Hessian kept (the batched one mirrors %s)",
                mujoco.__version__,
                WRITTEN_FOR,
            )
            _warned_version = True
        return False
    _solver._update_gradient = update_gradient
    return True
