"""The maze experiment's report stage: its evaluations as committed results.

For every finished evaluation `<out>/<evaluation>.json` (eval.habitat's rows with the
training run's config, budget and hardware beside them) and `.md`; then `summary.md`: the
main result and each ablation as SR and SPL, mean ± std over training seeds, with the
expert and a random policy on the same episodes; the few-shot table (method x expert
episodes per held-out scene); SR per scene and band of the main runs. Figures:
`main_sr_spl.png` (SR and SPL by scene and band, a bar per method) and `few_shot.png`.
"""

from __future__ import annotations

import os

import numpy as np

from eval.plots import plot_few_shot, plot_sr_spl
from eval.report import overall_row
from experiments.maze_nav import FUSION, MAIN, tables
from experiments.report import _write_atomic, copy_evaluations, learning_curves
from experiments.runner import seed_zero_name


def overall(ev: dict, policy: str = "model") -> dict | None:
    """An evaluation's row over every scene and band for `policy`."""
    return overall_row(ev["rows"], policy)


def by_run(exp, evals: dict[str, dict]) -> dict[str, list[dict]]:
    """Run (its seed-0 name) -> the overall model row of each training seed's evaluation."""
    out: dict[str, list[dict]] = {}
    for name, ev in evals.items():
        t = exp.training(ev["training"])
        if name != f"{t.name}_eval":  # another evaluation of the run (greedy, decoy): not a training seed
            continue
        run = seed_zero_name(t)
        row = overall(ev)
        if row is not None:
            out.setdefault(run, []).append(row)
    return out


def _mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values):.3f}"


def _table(rows: tuple[tuple[str, str], ...], runs: dict[str, list[dict]], budgets: dict[str, dict]) -> list[str]:
    lines = [
        "| method | run | training seeds | SR | SPL | geodesic left (m) | called STOP | SR per seed | "
        "steps (all phases) | "
        "train wall (seed 0) | hardware |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, run in rows:
        cells = runs.get(run)
        if not cells:
            lines.append(f"| {label} | {run} | 0 | not run | | | | | | | |")
            continue
        b = budgets[run]
        wall = f"{b['total_seconds'] / 60:.1f} min" + (f" (seed {b['seed']})" if b.get("seed") else "")
        per_seed = ", ".join(f"{c['success']:.3f}" for c in cells)
        lines.append(
            f"| {label} | {run} | {len(cells)} | {_mean_std([c['success'] for c in cells])} | "
            f"{_mean_std([c['spl'] for c in cells])} | {np.mean([c['distance_to_goal'] for c in cells]):.2f} | "
            f"{np.mean([c['stopped'] for c in cells]):.2f} | {per_seed} | "
            f"{b['total_steps']} | {wall} | {b['chain'][0]['hardware'] or '?'} |"
        )
    return lines


def _fusion_table(evals: dict[str, dict]) -> list[str]:
    """Each goal fusion's run, sampled and greedy: SR and SPL with its own goal image, SR with a
    decoy goal image (another episode's, scored at the own goal) and their ratio."""
    lines = [
        "| method | run | actions | SR | SPL | SR, decoy goal | decoy / own | called STOP | steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, run, sampled, greedy in FUSION:
        for decoding, name in (("sampled", sampled), ("greedy", greedy)):
            ev = evals.get(name)
            own = overall(ev) if ev else None
            decoy = overall(ev, "model (decoy goals)") if ev else None
            if own is None:
                lines.append(f"| {label} | {run} | {decoding} | not run | | | | | |")
                continue
            d = f"{decoy['success']:.3f}" if decoy else ""
            ratio = f"{decoy['success'] / own['success']:.2f}" if decoy and own["success"] else ""
            lines.append(
                f"| {label} | {run} | {decoding} | {own['success']:.3f} | {own['spl']:.3f} | {d} | {ratio} | "
                f"{own['stopped']:.2f} | {own['steps']:.0f} |"
            )
    return lines


def few_shot_runs(exp, evals: dict[str, dict]) -> dict[str, dict[int, list[float]]]:
    """Method -> {expert episodes per held-out scene in its training data (0: none, the
    training-scene run as it is): each run's SR}."""
    names = {d.name: d for d in exp.datasets}
    cells: dict[str, dict[int, list[float]]] = {}
    for name, ev in evals.items():
        t = exp.training(ev["training"])
        n = names[t.data[0]].episodes if name.startswith("ood") and not name.startswith("ood0_") else 0
        cells.setdefault(t.variant, {}).setdefault(n, []).append(overall(ev)["success"])
    return cells


def _few_shot_table(cells: dict[str, dict[int, list[float]]]) -> list[str]:
    sizes = sorted({n for by_n in cells.values() for n in by_n})
    lines = ["| method | " + " | ".join(f"{n} episodes / scene" for n in sizes) + " |", "|---|" + "---|" * len(sizes)]
    for m, by_n in cells.items():
        lines.append(f"| {m} | " + " | ".join(_mean_std(by_n[n]) if n in by_n else "" for n in sizes) + " |")
    return lines


def main_rows(exp, evals: dict[str, dict]) -> list[dict]:
    """The seed-0 rows of the main runs, their policy renamed to the method, and the expert's
    and the random policy's rows: eval.plots.plot_sr_spl's input."""
    rows = []
    for label, run in MAIN:
        ev = evals.get(f"{run}_eval")
        if ev is not None:
            rows += [dict(r, policy=label) for r in ev["rows"] if r["policy"] == "model"]
    ref = next((ev for ev in evals.values() if overall(ev, "expert")), None)
    if ref is not None:
        rows += [r for r in ref["rows"] if r["policy"] in ("expert", "random")]
    return rows


def _per_scene_table(rows: list[dict]) -> list[str]:
    detail = [r for r in rows if r["scene"] != "overall"]
    policies = list(dict.fromkeys(r["policy"] for r in detail))
    cells = list(dict.fromkeys((r["scene"], r["difficulty"]) for r in detail))
    by = {(r["policy"], r["scene"], r["difficulty"]): r for r in detail}
    lines = ["| scene | band | " + " | ".join(policies) + " |", "|---|---|" + "---|" * len(policies)]
    for scene, band in cells:
        vals = [f"{by[(p, scene, band)]['success']:.2f}" if (p, scene, band) in by else "" for p in policies]
        lines.append(f"| {scene} | {band} | " + " | ".join(vals) + " |")
    return lines


def summary_markdown(exp, evals: dict[str, dict], budgets: dict[str, dict]) -> str:
    main = {k: v for k, v in evals.items() if not k.startswith("ood")}
    ood = {k: v for k, v in evals.items() if k.startswith("ood")}
    runs = by_run(exp, main)
    # each run's budget column: its seed-0 training's, else (a later seed evaluated alone,
    # e.g. under --only) the first evaluated seed's, named
    base_budgets: dict[str, dict] = {}
    for k, ev in sorted(main.items()):
        t = exp.training(ev["training"])
        run = seed_zero_name(t)
        if t.name == run or run not in base_budgets:
            base_budgets[run] = dict(budgets[k], seed=t.seed)
    lines = [f"# {exp.name}", "", exp.description, ""]
    ref = next((ev for ev in main.values() if overall(ev, "expert")), None)
    for title, rows in tables(exp).items():
        lines += [f"## {title}", ""] + _table(rows, runs, base_budgets)
        if title == "Main result" and ref is not None:
            for policy in ("expert", "random"):
                r = overall(ref, policy)
                lines.append(
                    f"| {policy} (reference) | | | {r['success']:.3f} | {r['spl']:.3f} | {r['distance_to_goal']:.2f} | "
                    f"{r['stopped']:.2f} | | | | |"
                )
        lines.append("")
    if any(name in main for _, _, *names in FUSION for name in names):
        lines += (
            [
                "## Goal fusion: where the goal image enters (ModelConfig.goal_fusion)",
                "",
                "Training seed 0. The decoy row prompts the same model with another episode's goal image (same scene "
                "and band) and scores it at its own goal: a policy that reads its goal does worse so.",
                "",
            ]
            + _fusion_table(main)
            + [""]
        )
    rows = main_rows(exp, main)
    if rows:
        lines += ["## SR per scene and band (training seed 0)", ""] + _per_scene_table(rows) + [""]
    if ood:
        lines += [
            "## Few-shot on held-out scenes",
            "",
            "DualMind and IL-only fine-tuned from their training-scene runs, Scratch from random weights, on that "
            "many expert episodes of each held-out scene (0: the training-scene run as it is).",
            "",
        ]
        lines += _few_shot_table(few_shot_runs(exp, ood)) + [""]
    return "\n".join(lines) + "\n"


def write_report(runner, out: str) -> list[str]:
    """Writes the report files for every finished evaluation; returns their paths."""
    exp = runner.exp
    evals, budgets, written = copy_evaluations(runner, out, keys=("rows", "greedy", "state_sensors"))
    if not evals:
        return written
    path = os.path.join(out, "summary.md")
    _write_atomic(path, summary_markdown(exp, evals, budgets))
    written.append(path)
    rows = main_rows(exp, {k: v for k, v in evals.items() if not k.startswith("ood")})
    if rows:
        path = os.path.join(out, "main_sr_spl.png")
        plot_sr_spl(rows, path, title=f"ImageNav maze, {exp.name}: the main runs (training seed 0)")
        written.append(path)
    ood = {k: v for k, v in evals.items() if k.startswith("ood")}
    if ood:
        runs = few_shot_runs(exp, ood)
        path = os.path.join(out, "few_shot.png")
        plot_few_shot(
            {m: {n: float(np.mean(v)) for n, v in by_n.items()} for m, by_n in runs.items()},
            path,
            errors={m: {n: float(np.std(v)) for n, v in by_n.items()} for m, by_n in runs.items()},
            title=f"ImageNav maze, {exp.name}: few-shot on held-out scenes",
            ylabel="SR",
            unit="scene",
        )
        written.append(path)
    return written + learning_curves(runner, out)
