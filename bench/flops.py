"""Model FLOPs from a program's jaxpr: the multiply-adds of every matmul and convolution
(forward, backward and optimiser, as traced), 2 FLOPs each.

XLA's GPU cost analysis does not count the FLOPs of the cuBLAS/cuDNN calls it emits (it
reported ~60 GFLOP per Phase I sample where the six ViT-B/16 frames alone need ~630), so
MFU is computed from this count, which is the same on every backend.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jcore


def _dot_flops(eqn) -> float:
    lhs, rhs = (v.aval.shape for v in eqn.invars[:2])
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    batch = math.prod(lhs[d] for d in lb)
    contract = math.prod(lhs[d] for d in lc)
    lfree = math.prod(s for d, s in enumerate(lhs) if d not in lc and d not in lb)
    rfree = math.prod(s for d, s in enumerate(rhs) if d not in rc and d not in rb)
    return 2.0 * batch * contract * lfree * rfree


def _conv_flops(eqn) -> float:
    out = eqn.outvars[0].aval.shape
    rhs = eqn.invars[1].aval.shape
    dn = eqn.params["dimension_numbers"]
    # kernel: out-feature dim, in-feature dim, spatial dims
    k_in = rhs[dn.rhs_spec[1]]
    k_spatial = math.prod(rhs[d] for d in dn.rhs_spec[2:])
    return 2.0 * math.prod(out) * k_in * k_spatial


def _sub_jaxprs(eqn):
    for p in eqn.params.values():
        items = p if isinstance(p, (list, tuple)) else (p,)
        for item in items:
            if isinstance(item, jcore.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jcore.Jaxpr):
                yield item


def jaxpr_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        elif name == "scan":
            total += eqn.params["length"] * jaxpr_flops(eqn.params["jaxpr"].jaxpr)
        elif name == "cond":
            total += max(jaxpr_flops(b.jaxpr) for b in eqn.params["branches"])
        else:
            for sub in _sub_jaxprs(eqn):
                total += jaxpr_flops(sub)  # pjit, custom_vjp/jvp, remat, while (one trip)
    return total


def count_flops(fn, *args) -> float:
    """Matmul + conv FLOPs of one call of fn(*args), after dead-code elimination: work whose
    results are never used (e.g. gradients of frozen parameters, which the optimiser mask
    discards and XLA therefore never runs) is not counted."""
    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    try:
        from jax._src.interpreters import partial_eval as pe  # no public DCE entry point

        jaxpr, _ = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
    except Exception:  # pragma: no cover - a JAX without it: count everything (upper bound)
        pass
    return jaxpr_flops(jaxpr)
