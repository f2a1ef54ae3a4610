"""Name the kernels of a train-step profile (a benchmark tool, not a test): joins the kernel
table that `bench/train_step.py --profile` writes with the optimised HLO it saves beside it,
so each kernel shows its output shape and the model code it came from (XLA's op_name
metadata, e.g. `transpose(jvp(DualMind.encode_obs))/image_encoder/blocks_3/fc1`).

    python bench/hlo_fusions.py train_xla.json paper_p1_b128_xla.hlo.txt.gz [--top 40]
"""

from __future__ import annotations

import argparse
import gzip
import json
import re

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = (.+?) (fusion|custom-call)\((.*)$")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def norm(name: str) -> str:
    return re.sub(r"[.\-]", "_", name)


def hlo_instructions(path: str) -> dict[str, dict]:
    """Fusion and custom-call instructions of the entry and called computations, by name
    with '.' and '-' as '_' (how the GPU kernels are named)."""
    opener = gzip.open if path.endswith(".gz") else open
    out = {}
    with opener(path, "rt") as f:
        for line in f:
            m = _INSTR.match(line)
            if not m:
                continue
            name, shape, kind, rest = m.groups()
            op = _OP_NAME.search(rest)
            target = re.search(r'custom_call_target="([^"]*)"', rest)
            out[norm(name)] = dict(
                name=name,
                shape=shape[:80],
                kind=kind,
                target=target.group(1) if target else None,
                op_name=op.group(1) if op else "",
            )
    return out


def short(op_name: str) -> str:
    """Drop the jit(update)/ prefix and JAX's transform wrappers' noise."""
    s = op_name.replace("jit(update)/", "")
    return s[:140]


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python bench/hlo_fusions.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python bench/hlo_fusions.py train_xla.json paper_p1_b128_xla.hlo.txt.gz --top 40",
    )
    ap.add_argument("profile_json", help="bench/train_step.py --out JSON (a row with a profile)")
    ap.add_argument("hlo", help="the .hlo.txt(.gz) saved beside the profile")
    ap.add_argument("--row", type=int, default=0)
    ap.add_argument("--top", type=int, default=40)
    args = ap.parse_args(argv)
    row = json.load(open(args.profile_json))["rows"][args.row]
    prof = row["profile"]
    instrs = hlo_instructions(args.hlo)
    steps = prof.get("steps", 1)
    print(
        f"{row['preset']} phase {row['phase']} batch {row['batch']}: {row['step_ms']:.1f} ms a step, "
        f"{len(instrs)} fusion/custom-call instructions in the HLO"
    )
    for k in prof["top"][: args.top]:
        hlo_op = (k.get("args") or {}).get("hlo_op") or k["name"]
        ins = instrs.get(norm(hlo_op)) or instrs.get(norm(k["name"]))
        where = f"{ins['shape']:40s} {short(ins['op_name'])}" if ins else "(not in the HLO)"
        print(f"{k['us'] / steps / 1e3:7.2f} ms  {k['name'][:44]:44s} {where}")


if __name__ == "__main__":
    main()
