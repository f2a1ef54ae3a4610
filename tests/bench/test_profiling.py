"""bench/profiling.py reads jax.profiler traces back: kernel time by name, and kernel launches
and time by the JAX scope of the HLO op that launched them (the MJX step's profile)."""

import gzip
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from bench.profiling import kernel_table, scope_of, scope_table  # noqa: E402

# op_names as the MJX step's HLO carries them: a solver matmul and a collision add
SOLVE_OP = "jit(step_one)/vmap()/while/body/eval_jaxpr/step/forward/solve/while/body/dot_general"
COLLISION_OP = "jit(step_one)/vmap()/while/body/step/forward/collision/add"
HLO = f"""
HloModule jit_step_one, entry_computation_layout={{}}
  %fusion.12 = f32[8,711,15]{{2,1,0}} fusion(%p0), kind=kLoop, metadata={{op_name="{SOLVE_OP}"}}
  ROOT %loop_add-fusion.3 = f32[8,3]{{1,0}} fusion(%p1), kind=kLoop, metadata={{op_name="{COLLISION_OP}"}}
"""


def _trace(tmp_path, events):
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    meta = [
        dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
        dict(ph="M", name="thread_name", pid=1, tid=7, args=dict(name="Stream #13(Compute)")),
        dict(ph="M", name="thread_name", pid=1, tid=8, args=dict(name="XLA Ops")),
        dict(ph="M", name="process_name", pid=2, args=dict(name="/host:CPU")),
    ]
    with gzip.open(d / "host.trace.json.gz", "wt") as f:
        json.dump(dict(traceEvents=meta + events), f)
    return str(tmp_path)


def test_scope_table_counts_launches_and_time_by_scope(tmp_path):
    ev = [dict(ph="X", pid=1, tid=7, name="fusion_12", dur=10.0, args=dict(hlo_op="fusion.12")) for _ in range(6)]
    ev += [dict(ph="X", pid=1, tid=7, name="loop_add_fusion_3", dur=3.0, args=dict(hlo_op="loop_add-fusion.3"))] * 2
    ev += [dict(ph="X", pid=1, tid=7, name="memcpy", dur=1.0, args={})]  # no HLO op: unmapped
    ev += [
        dict(ph="X", pid=1, tid=8, name="fusion.12", dur=99.0, args={}),  # XLA's op line: not a kernel
        dict(ph="X", pid=2, tid=1, name="host work", dur=500.0, args={}),
    ]  # host: not the GPU
    t = scope_table(_trace(tmp_path, ev), HLO, steps=2, depth=6)
    assert t["launches_per_step"] == 4.5 and t["kernel_us_per_step"] == 33.5
    rows = {r["scope"]: r for r in t["by_scope"]}
    assert rows["while/body/step/forward/solve/while"] == dict(
        scope="while/body/step/forward/solve/while", launches_per_step=3.0, us_per_step=30.0
    )
    assert rows["while/body/step/forward/collision"]["us_per_step"] == 3.0
    assert rows["(unmapped)"]["launches_per_step"] == 0.5
    assert [r["scope"] for r in t["by_scope"]][0] == "while/body/step/forward/solve/while"  # most time first


def test_kernel_table_and_missing_trace(tmp_path):
    ev = [
        dict(ph="X", pid=1, tid=7, name="sm90_xmma_gemm", dur=5.0, args={}),
        dict(ph="X", pid=1, tid=7, name="loop_fusion", dur=2.0, args={}),
    ]
    t = kernel_table(_trace(tmp_path, ev))
    assert t["total_us"] == 7.0 and t["by_kind_us"] == dict(matmul=5.0, other=2.0)
    assert "error" in kernel_table(str(tmp_path / "nothing")) and "error" in scope_table(str(tmp_path / "x"), "", 1)


def test_scope_of_drops_wrappers_and_the_primitive():
    assert scope_of(SOLVE_OP, 3) == "while/body/step"
    assert scope_of("jit(f)/add", 4) == "(top)"


def test_cpu_trace_counts_xla_ops_of_the_program(tmp_path):
    """On the CPU backend there is no GPU stream: XLA's runtime events (one per executed HLO op)
    stand in for kernel launches, and other programs' ops are left out by module name."""
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    meta = [
        dict(ph="M", name="process_name", pid=5, args=dict(name="/host:CPU")),
        dict(ph="M", name="thread_name", pid=5, tid=1, args=dict(name="tf_XLAEigen/1")),
    ]
    ev = [
        dict(ph="X", pid=5, tid=1, name="fusion.12", dur=2.0, args=dict(hlo_op="fusion.12", hlo_module="jit_step_one"))
    ] * 4
    ev += [dict(ph="X", pid=5, tid=1, name="copy", dur=9.0, args=dict(hlo_op="copy", hlo_module="jit_squeeze"))]
    ev += [dict(ph="X", pid=5, tid=1, name="python work", dur=50.0, args={})]
    with gzip.open(d / "h.trace.json.gz", "wt") as f:
        json.dump(dict(traceEvents=meta + ev), f)
    t = scope_table(str(tmp_path), HLO, steps=2, depth=6)
    assert t["device"] == "cpu" and t["launches_per_step"] == 2.0 and t["kernel_us_per_step"] == 4.0
    assert t["by_scope"][0]["scope"] == "while/body/step/forward/solve/while"
