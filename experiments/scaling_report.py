"""The report of experiments/metaworld_scaling.py: SR against training samples per method.

Writes every finished evaluation as `<out>/<evaluation>.json` and `.md` (experiments/report.py's
records), then `scaling.json` (per method and budget: samples, steps, validation SR, evaluation
SR and its tasks at SR >= 0.9, with the largest budget's mean and std over the training seeds of
experiments/metaworld_state's runs; the hyper-parameter sweep's validation SR per setting and
method, and each method's choice, the highest), `scaling.md` (the same as tables) and
`scaling.png`. The reference point (metaworld_state's runs) is kept apart from the study's own.
"""

from __future__ import annotations

import json
import os

import numpy as np

from eval.plots import plot_scaling
from experiments.report import EVAL_KEYS, _read_json, _write_atomic, copy_evaluations, learning_curves

SOLVED = 0.9  # a task counts as solved at this SR


def _model(ev: dict) -> tuple[float, int]:
    """(mean SR over tasks, tasks at SR >= SOLVED) of an evaluation record."""
    sr = [r["sr"] for r in ev["rows"] if r["policy"] == "model"]
    return float(np.mean(sr)), int(sum(x >= SOLVED for x in sr))


def points(runner, evals: dict[str, dict]) -> dict[str, list[dict]]:
    """Method -> one point per budget with a finished evaluation or validation."""
    from experiments.metaworld_scaling import METHODS, runs_of, settings_of

    s = settings_of(runner.exp)
    out: dict[str, list[dict]] = {m: [] for m in METHODS}
    for method in METHODS:
        for b in s["budgets"]:
            run = runs_of(method, f"b{b}")[-1]
            ev, val = evals.get(f"{run}_eval"), evals.get(f"{run}_val")
            if ev is None and val is None:
                continue
            point = dict(steps=b, samples=b * s["batch"], runs=[run], source="this study")
            if ev is not None:
                point["eval_sr"], point["eval_solved"] = _model(ev)
                point["tasks"] = len(ev["tasks"])
                point["train_seconds"] = ev["budget"]["total_seconds"]
            if val is not None:
                point["val_sr"], point["val_solved"] = _model(val)
            out[method].append(point)
    return out


def reference(runner) -> dict[str, dict]:
    """Method -> the reference point: experiments/metaworld_state's runs of the same recipe,
    their evaluation SR as mean and std over training seeds (none where the scale names none)."""
    from experiments.metaworld_scaling import METHODS, settings_of

    s = settings_of(runner.exp)
    ref, out = s.get("reference"), {}
    for method in METHODS if ref else ():
        found = [
            _read_json(p)
            for p in (os.path.join(ref["results"], f"{r}_eval.json") for r in ref["runs"][method])
            if os.path.exists(p)
        ]
        if found:
            srs = [_model(ev) for ev in found]
            out[method] = dict(
                steps=ref["steps"],
                samples=ref["steps"] * s["batch"],
                runs=list(ref["runs"][method][: len(found)]),
                source=os.path.relpath(ref["results"], os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                eval_sr=float(np.mean([x for x, _ in srs])),
                eval_std=float(np.std([x for x, _ in srs])),
                eval_solved=float(np.mean([n for _, n in srs])),
                tasks=len(found[0]["tasks"]),
                train_seconds=float(np.mean([ev["budget"]["total_seconds"] for ev in found])),
            )
    return out


def sweep(runner, evals: dict[str, dict]) -> dict[str, dict]:
    """Method -> the sweeps' settings with their validation SR (those evaluated) and the one
    chosen at each budget of samples (`chosen`, keyed by the samples): the highest validation
    SR, the same rule for every method."""
    from experiments.metaworld_scaling import METHODS, runs_of, settings_of, sweep_points

    out = {}
    for method in METHODS:
        rows = []
        for tag, lr, batch, steps in sweep_points(settings_of(runner.exp)):
            val = evals.get(f"{runs_of(method, tag)[-1]}_val")
            if val is not None:
                sr, _ = _model(val)
                run = runs_of(method, tag)[-1]
                rows.append(dict(lr=lr, batch=batch, steps=steps, samples=steps * batch, run=run, val_sr=sr))
        chosen = {}
        for samples in dict.fromkeys(r["samples"] for r in rows):
            best = max((r for r in rows if r["samples"] == samples), key=lambda r: r["val_sr"])
            chosen[str(samples)] = dict(lr=best["lr"], batch=best["batch"])
        if rows:
            out[method] = dict(settings=rows, chosen=chosen)
    return out


def sweep_markdown(found: dict[str, dict]) -> str:
    lines = [
        "## Hyper-parameters, chosen on validation SR",
        "",
        "| method | lr | batch | steps | samples | validation SR | chosen |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, f in found.items():
        for r in f["settings"]:
            best = f["chosen"][str(r["samples"])]
            chosen = "yes" if (r["lr"], r["batch"]) == (best["lr"], best["batch"]) else ""
            lines.append(
                f"| {method} | {r['lr']:g} | {r['batch']} | {r['steps']:,} | {r['samples']:,} | {r['val_sr']:.3f} "
                f"| {chosen} |"
            )
    return "\n".join(lines) + "\n"


def markdown(curves: dict[str, list[dict]], refs: dict[str, dict], description: str) -> str:
    lines = [
        "# Meta-World ML45 (state): SR against the training budget",
        "",
        description,
        "",
        "| method | steps | samples | validation SR | evaluation SR | tasks at SR >= 0.9 | train wall | runs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for method, pts in curves.items():
        for p in sorted(pts, key=lambda p: p["samples"]) + ([refs[method]] if method in refs else []):
            val = f"{p['val_sr']:.3f}" if "val_sr" in p else "–"
            sr = "–"
            if "eval_sr" in p:
                sr = f"{p['eval_sr']:.3f}" + (f" ± {p['eval_std']:.3f}" if "eval_std" in p else "")
            solved = "–"
            if "eval_solved" in p:
                n = p["eval_solved"]
                solved = f"{n:.1f} / {p['tasks']}" if "eval_std" in p else f"{n} / {p['tasks']}"
            wall = f"{p['train_seconds'] / 60:.1f} min" if p.get("train_seconds") else "–"
            lines.append(
                f"| {method} | {p['steps']:,} | {p['samples']:,} | {val} | {sr} | {solved} | {wall} | "
                f"{', '.join(p['runs'])} ({p['source']}) |"
            )
    return "\n".join(lines) + "\n"


def write_report(runner, out: str) -> list[str]:
    """The report files of every finished evaluation; returns their paths."""
    evals, _, written = copy_evaluations(runner, out, keys=(*EVAL_KEYS, "variations"))
    curves = points(runner, evals)
    if not any(curves.values()):
        return written + learning_curves(runner, out)
    found, refs = sweep(runner, evals), reference(runner)
    path = os.path.join(out, "scaling.json")
    record = dict(description=runner.exp.description, methods=curves, reference=refs, sweep=found)
    _write_atomic(path, json.dumps(record, indent=1))
    md = os.path.join(out, "scaling.md")
    text = markdown(curves, refs, runner.exp.description) + ("\n" + sweep_markdown(found) if found else "")
    _write_atomic(md, text)
    png = os.path.join(out, "scaling.png")
    plot_scaling(
        curves, png, references=refs,
        title=f"Meta-World ML45 (state), {runner.exp.name}: SR against training samples",
    )  # fmt: skip
    return written + [path, md, png] + learning_curves(runner, out)
