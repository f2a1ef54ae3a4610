"""Parameter counts per preset, per component and per phase (trainable vs frozen).

    python -m dm_jax.param_report --preset paper [--tokenization single] [--json]

Counts come from the abstract parameter tree (`jax.eval_shape`), so even `paper` costs no
memory. Phase I = DualMind's self-supervised phase; Phase II = its prompt-conditioned phase
with `--no-train-blocks` ("phase2": cross-attention, prompt projections, BC head) and with its
default set ("phase2+blocks": the causal blocks too; docs/design.md, Phase II).
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from cmdline import examples
from dm_jax.config import PRESETS, get_config
from dm_jax.model import init_params, param_count
from dm_jax.objectives import get_objective, trainable_labels


def _trainable(params, labels) -> int:
    return int(
        sum(
            np.prod(x.shape)
            for x, l in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(labels))
            if l == "train"
        )
    )


def param_report(preset: str, **overrides) -> dict:
    cfg = get_config(preset, **overrides)
    params = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    total = param_count(params)
    components = {k: param_count(v) for k, v in params.items() if k != "trunk"}
    trunk = params["trunk"]
    components["trunk.causal_blocks"] = param_count({k: v for k, v in trunk.items() if not k.startswith("xattn_")})
    components["trunk.cross_attention"] = param_count({k: v for k, v in trunk.items() if k.startswith("xattn_")})
    phases = {}
    for name, (variant, phase, blocks) in {
        "phase1": ("dualmind", 1, False),
        "phase2": ("dualmind", 2, False),
        "phase2+blocks": ("dualmind", 2, True),
        "il_only": ("il_only", 2, False),
        "gato_ct": ("gato_ct", 2, False),
    }.items():
        obj = get_objective(variant, phase, train_blocks=blocks)
        n = _trainable(params, trainable_labels(params, cfg, obj))
        phases[name] = {"trainable": n, "frozen_or_unused": total - n}
    return {"preset": preset, "overrides": overrides, "total": total, "components": components, "phases": phases}


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python -m dm_jax.param_report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=examples("python -m dm_jax.param_report --preset paper --json"),
    )
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    ap.add_argument("--tokenization", choices=["multi", "single", "state_only"], default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    overrides = {"tokenization": args.tokenization} if args.tokenization else {}
    rep = param_report(args.preset, **overrides)
    if args.json:
        print(json.dumps(rep, indent=1))
        return rep
    print(f"preset {args.preset} {overrides or ''}: {rep['total'] / 1e6:.2f}M parameters")
    for k, v in sorted(rep["components"].items(), key=lambda kv: -kv[1]):
        print(f"  {k:24} {v / 1e6:9.3f}M")
    for k, v in rep["phases"].items():
        print(f"  {k:14} trainable {v['trainable'] / 1e6:8.2f}M   frozen/unused {v['frozen_or_unused'] / 1e6:8.2f}M")
    return rep


if __name__ == "__main__":
    main()
