"""The report stage: an experiment's evaluations as committed results.

For every finished evaluation: `<out>/<evaluation>.json` (the per-task rows with the
training run's budget and hardware beside them) and `.md`; then `summary.md` (mean SR and
expert score per method, per-task SR side by side in the layout of the paper's Tables 7/8),
`sr_per_task.png` (SR per task per method as bars) and `learning_curves.png` (every run's
loss terms, learning rate and gradient norm from its `history.jsonl`).
"""

from __future__ import annotations

import json
import os

import numpy as np

from eval.plots import plot_sr_per_task
from train.plot import plot_learning_curves


def _read_json(path: str):
    with open(path) as f:
        return json.load(f)


def _write_atomic(path: str, text: str) -> None:
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


def _marker(runner, stage: str, name: str) -> dict | None:
    path = runner._marker(stage, name)
    return _read_json(path) if os.path.exists(path) else None


def budget(runner, training_name: str) -> dict:
    """A run's budget: its steps, batch, samples, wall time and hardware, with those of the
    runs it started from (a Phase II run's Phase I) added to its totals."""
    t = runner.exp.training(training_name)
    mark = _marker(runner, f"phase{t.phase}", t.name) or {}
    own = dict(
        run=t.name,
        steps=t.steps,
        batch_size=t.batch_size,
        samples=t.steps * t.batch_size,
        seconds=mark.get("seconds"),
        hardware=mark.get("hardware"),
    )
    chain = [own]
    if t.init_from:
        chain += budget(runner, t.init_from)["chain"]
    return dict(
        chain=chain,
        total_steps=sum(c["steps"] for c in chain),
        total_samples=sum(c["samples"] for c in chain),
        total_seconds=sum(c["seconds"] or 0.0 for c in chain),
    )


def history(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


PAPER_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "paper_metaworld_ml45.json")


def paper_table() -> dict:
    """The paper's per-task ML45 SR and return by method (appendix Tables 7 and 8, images)."""
    return _read_json(PAPER_FILE)


def summary_markdown(exp, evals: dict[str, dict], budgets: dict[str, dict]) -> str:
    lines = [
        f"# {exp.name}",
        "",
        exp.description,
        "",
        "| evaluation | run | mean SR | tasks with SR >= 0.9 | expert score | steps (all phases) | "
        "samples | train wall | hardware |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, ev in evals.items():
        rows = [r for r in ev["rows"] if r["policy"] == "model"]
        sr = np.mean([r["sr"] for r in rows])
        score = np.nanmean([r["expert_score"] for r in rows])
        b = budgets[name]
        hw = b["chain"][0]["hardware"] or "?"
        lines.append(
            f"| {name} | {ev['training']} | {sr:.3f} | {sum(r['sr'] >= 0.9 for r in rows)}/{len(rows)} | "
            f"{score:.2f} | {b['total_steps']} | {b['total_samples']} | {b['total_seconds'] / 60:.1f} min | "
            f"{hw} |"
        )
    tasks = list(dict.fromkeys(r["task"] for ev in evals.values() for r in ev["rows"]))
    names = list(evals)
    # the paper's rows for the variants evaluated here (its numbers are with 224x224 images)
    paper = paper_table()["methods"]
    variants = list(dict.fromkeys(exp.training(ev["training"]).variant for ev in evals.values()))
    paper_cols = [v for v in variants if v in paper]
    head = names + [f"paper {v}" for v in paper_cols]
    lines += [
        "",
        "## SR per task",
        "",
        "Paper columns: the DualMind appendix, Tables 7/8 (ML45 with 224x224 images).",
        "",
        "| task | " + " | ".join(head) + " |",
        "|---|" + "---|" * len(head),
    ]
    by = {(n, r["task"]): r for n, ev in evals.items() for r in ev["rows"] if r["policy"] == "model"}
    for task in tasks:
        cells = [f"{by[(n, task)]['sr']:.1f}" if (n, task) in by else "" for n in names]
        cells += [f"{paper[v][task]['sr']:.1f}" if task in paper[v] else "" for v in paper_cols]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    cells = [f"**{np.mean([by[(n, t)]['sr'] for t in tasks if (n, t) in by]):.3f}**" for n in names]
    cells += [f"**{np.mean([paper[v][t]['sr'] for t in tasks if t in paper[v]]):.3f}**" for v in paper_cols]
    lines.append("| **mean** | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sr_series(evals: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Evaluation name -> {task: the model's SR}, for eval.plots.plot_sr_per_task."""
    return {name: {r["task"]: r["sr"] for r in ev["rows"] if r["policy"] == "model"} for name, ev in evals.items()}


def write_report(runner, out: str) -> list[str]:
    """Writes the report files for every finished evaluation; returns their paths."""
    exp = runner.exp
    os.makedirs(out, exist_ok=True)
    evals, budgets, written = {}, {}, []
    for e in runner._selected(exp.evaluations):
        if not os.path.exists(runner.eval_path(e.name)):
            continue
        ev = _read_json(runner.eval_path(e.name))
        b = budget(runner, e.training)
        record = dict(
            evaluation=e.name,
            training=e.training,
            config=exp.training(e.training).__dict__,
            budget=b,
            **{k: ev[k] for k in ("rows", "means", "seeds", "tasks", "window", "backend", "policy_dtype") if k in ev},
            eval_seconds=ev.get("seconds"),
        )
        evals[e.name], budgets[e.name] = record, b
        path = os.path.join(out, f"{e.name}.json")
        _write_atomic(path, json.dumps(record, indent=1, default=str))
        written.append(path)
        if os.path.exists(runner.eval_path(e.name, "md")):
            md = os.path.join(out, f"{e.name}.md")
            with open(runner.eval_path(e.name, "md")) as f:
                _write_atomic(md, f.read())
            written.append(md)
    if evals:
        path = os.path.join(out, "summary.md")
        _write_atomic(path, summary_markdown(exp, evals, budgets))
        written.append(path)
        path = os.path.join(out, "sr_per_task.png")
        seeds = sorted({ev.get("seeds") for ev in evals.values()} - {None})
        plot_sr_per_task(
            sr_series(evals),
            path,
            title=f"Meta-World ({exp.name}): success rate per task",
            ylabel=f"success rate ({'/'.join(map(str, seeds))} seeds)" if seeds else "success rate",
        )
        written.append(path)
    runs = {
        t.name: history(os.path.join(runner.train_dir(t.name), "history.jsonl"))
        for t in runner._selected(exp.trainings)
    }
    runs = {k: v for k, v in runs.items() if v}
    if runs:
        path = os.path.join(out, "learning_curves.png")
        plot_learning_curves(runs, path)
        written.append(path)
    return written
