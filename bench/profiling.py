"""GPU kernel time from a jax.profiler trace (a benchmark tool): the perfetto/Chrome trace JSON
that `jax.profiler.trace(dir, create_perfetto_trace=True)` writes, read back as the GPU's
events. `kernel_table` sums them by kernel name and kind (the train-step benchmark);
`scope_table` sums them by the JAX source scope of the HLO op that launched each kernel
(the MJX benchmark, whose step is thousands of small kernels: where the launches and the
time go, e.g. collision vs constraint solver vs line search)."""

from __future__ import annotations

import glob
import gzip
import json
import os
import re


def gpu_events(trace_dir: str):
    """(line, name, dur_us, args) of every complete event on a GPU; line is "kernels" (a
    stream: one event per kernel), "ops" or "modules" (XLA's lines over the same time, so
    each line is summed apart and nothing is counted twice). Also returns the trace path and
    the process / GPU thread names. Without a GPU in the trace (the CPU backend), the XLA CPU
    runtime's per-op events (those naming an `hlo_op`) are the "kernels": on a GPU each of
    them would be a kernel launch, so their count per step is the launch count to expect.
    Raises FileNotFoundError when there is no trace."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
    if not paths:
        raise FileNotFoundError(f"no trace under {trace_dir}")
    events = json.load(gzip.open(paths[-1])).get("traceEvents", [])
    pname = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    tname = {
        (e["pid"], e["tid"]): e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    gpu_pids = {pid for pid, n in pname.items() if "gpu" in n.lower() or "/device:" in n.lower()}
    out = []
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in gpu_pids and "dur" in e:
            t = tname.get((e["pid"], e.get("tid")), "")
            line = "ops" if "op" in t.lower() else "modules" if "module" in t.lower() else "kernels"
            out.append((line, e["name"], float(e["dur"]), e.get("args") or {}))
    if not gpu_pids:  # the CPU backend: XLA's runtime events, one per executed HLO op
        out = [
            ("kernels", e["name"], float(e["dur"]), e["args"])
            for e in events
            if e.get("ph") == "X" and "dur" in e and "hlo_op" in (e.get("args") or {})
        ]
    meta = dict(
        trace=paths[-1],
        process_names=sorted(set(pname.values())),
        device="gpu" if gpu_pids else "cpu",
        thread_names=sorted({t for (pid, _), t in tname.items() if pid in gpu_pids}),
    )
    return out, meta


def kernel_kind(name: str) -> str:
    low = name.lower()
    if any(k in low for k in ("gemm", "xmma", "cublas", "cutlass", "sm90_", "matmul", "dot")):
        return "matmul"
    if any(k in low for k in ("flash", "fmha", "cudnn", "attention", "softmax")):
        return "attention"
    if any(k in low for k in ("memcpy", "memset")):
        return "copy"
    return "other"


def kernel_table(trace_dir: str, top: int = 40) -> dict:
    """Kernel time by kernel name and by kind (matmul, attention, copy, other)."""
    try:
        events, meta = gpu_events(trace_dir)
    except FileNotFoundError as e:
        return {"error": str(e)}
    lines: dict = {}
    args_of: dict = {}
    for line, name, dur, args in events:
        table = lines.setdefault(line, {})
        table[name] = table.get(name, 0.0) + dur
        if line == "kernels" and name not in args_of:  # which HLO op launched it
            args_of[name] = {k: str(v)[:200] for k, v in args.items()}
    by_name = lines.get("kernels", {})
    by_kind: dict = {}
    for n, d in by_name.items():
        by_kind[kernel_kind(n)] = by_kind.get(kernel_kind(n), 0.0) + d
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1])[:top]
    ops = sorted(lines.get("ops", {}).items(), key=lambda kv: -kv[1])[:top]
    return {
        **meta,
        "total_us": sum(by_name.values()),
        "by_kind_us": by_kind,
        "top": [{"name": n[:160], "us": d, "kind": kernel_kind(n), "args": args_of.get(n, {})} for n, d in ranked],
        "top_ops": [{"name": n[:160], "us": d} for n, d in ops],
    }


_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = .*?op_name=\"([^\"]*)\"")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name (with '.' and '-' as '_', as kernels are named) -> its op_name."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            out[re.sub(r"[.\-]", "_", m.group(1))] = m.group(2)
    return out


def scope_of(op_name: str, depth: int) -> str:
    """The first `depth` JAX scopes of an op_name below the jit/vmap wrappers, without the
    primitive at its end: 'jit(step_one)/vmap()/while/body/step/forward/solve/while/body/dot_general'
    -> 'while/body/step/forward/solve' at depth 5."""
    parts = [
        p for p in op_name.split("/") if not p.startswith(("jit(", "vmap(", "jvp(", "transpose(")) and p != "eval_jaxpr"
    ]
    return "/".join(parts[:-1][:depth]) or "(top)"


def scope_table(trace_dir: str, hlo_text: str, steps: int, depth: int = 8, top: int = 30) -> dict:
    """Kernel launches and kernel time per step by JAX scope (see scope_of), for a trace of
    `steps` calls of one compiled program whose optimised HLO is `hlo_text` (events of other
    programs, e.g. the host's small jits, are left out where the trace names their module)."""
    try:
        events, meta = gpu_events(trace_dir)
    except FileNotFoundError as e:
        return {"error": str(e)}
    names = hlo_op_names(hlo_text)
    module = re.match(r"\s*HloModule\s+([\w.\-]+)", hlo_text)
    if module:
        events = [ev for ev in events if ev[3].get("hlo_module") in (None, module.group(1))]
    by_scope: dict = {}
    launches, total = 0, 0.0
    for line, name, dur, args in events:
        if line != "kernels":
            continue
        launches += 1
        total += dur
        hlo_op = re.sub(r"[.\-]", "_", str(args.get("hlo_op") or name))
        scope = scope_of(names.get(hlo_op, ""), depth) if hlo_op in names else "(unmapped)"
        n, d = by_scope.get(scope, (0, 0.0))
        by_scope[scope] = (n + 1, d + dur)
    ranked = sorted(by_scope.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        **meta,
        "steps": steps,
        "launches_per_step": launches / steps,
        "kernel_us_per_step": total / steps,
        "by_scope": [{"scope": s, "launches_per_step": n / steps, "us_per_step": d / steps} for s, (n, d) in ranked],
    }


# What an XLA:CPU op of the training step computes, from its op_name (the JAX scopes):
# the first pattern that matches names the category.
CPU_OP_CATEGORIES = (
    ("GELU", ("/mlp/erf", "/mlp/mul", "/mlp/add", "/mlp/integer_pow", "/mlp/tanh")),
    ("dropout", ("Dropout", "random_bits", "threefry", "bernoulli")),
    ("attention core", ("bqhd", "bhqk", "/attn/softmax", "/attn/exp", "/attn/reduce_", "/attn/sub", "/attn/div")),
    ("layer norms", ("/ln1/", "/ln2/", "/ln_f/", "/ln/")),
    ("dense matmuls", ("dot_general",)),
    ("argmax", ("argmax",)),
)


def op_category(op_name: str, opcode: str, instruction: str = "") -> str:
    if instruction.startswith("iota_reduce"):  # argmax's (value, index) reduction
        return "argmax"
    for name, patterns in CPU_OP_CATEGORIES:
        if any(p in op_name for p in patterns):
            return name
    if opcode == "copy" or not op_name:
        return "copies, unnamed"
    if "transpose(" in op_name or "jvp(" in op_name:
        return "other forward / backward"
    return "optimiser, other"


def cpu_op_table(trace_dir: str, hlo_text: str, steps: int) -> dict:
    """XLA:CPU op time per step by what the ops compute (CPU_OP_CATEGORIES), for a trace of
    `steps` calls of one compiled program whose optimised HLO is `hlo_text`. Op time is summed
    over the runtime's threads, so it exceeds the wall time where ops ran side by side."""
    try:
        events, meta = gpu_events(trace_dir)
    except FileNotFoundError as e:
        return {"error": str(e)}
    module = re.match(r"\s*HloModule\s+([\w.\-]+)", hlo_text)
    if module:
        events = [ev for ev in events if ev[3].get("hlo_module") in (None, module.group(1))]
    info = {}
    for line in hlo_text.splitlines():
        m = re.match(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = .*? ([\w\-]+)\(", line)
        if m:
            op = re.search(r'op_name="([^"]*)"', line)
            info[m.group(1)] = (op.group(1) if op else "", m.group(2))
    by: dict = {}
    for _, name, dur, args in events:
        instruction = str(args.get("hlo_op") or name)
        op_name, opcode = info.get(instruction, ("", ""))
        category = op_category(op_name, opcode, instruction)
        n, d = by.get(category, (0, 0.0))
        by[category] = (n + 1, d + dur)
    total = sum(d for _, d in by.values())
    return {
        **meta,
        "steps": steps,
        "ops_per_step": sum(n for n, _ in by.values()) / steps,
        "op_ms_per_step": total / steps / 1e3,
        "by_category": [
            {"category": k, "ops_per_step": n / steps, "ms_per_step": d / steps / 1e3, "share": d / total}
            for k, (n, d) in sorted(by.items(), key=lambda kv: -kv[1][1])
        ],
    }
