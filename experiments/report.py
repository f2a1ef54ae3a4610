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

from eval.plots import plot_few_shot, plot_sr_per_task
from experiments import runner as runner_lib
from experiments.runner import seed_zero_name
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


def _run_table(evals: dict[str, dict], budgets: dict[str, dict]) -> list[str]:
    lines = [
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
    return lines


def seed_runs(exp, evals: dict[str, dict]) -> dict[str, list[tuple[float, int]]]:
    """Run (its seed-0 name) -> (mean SR, tasks at SR >= 0.9) of each training seed's
    evaluation, in the evaluations' order: a run trained under seed k is named `<run>_s<k>`."""
    out: dict[str, list[tuple[float, int]]] = {}
    for ev in evals.values():
        t = exp.training(ev["training"])
        run = seed_zero_name(t)
        srs = [r["sr"] for r in ev["rows"] if r["policy"] == "model"]
        out.setdefault(run, []).append((float(np.mean(srs)), sum(sr >= 0.9 for sr in srs)))
    return out


def _seeds_table(exp, evals: dict[str, dict]) -> list[str]:
    """Mean SR and tasks at SR >= 0.9 as mean ± std over training seeds, for the runs trained
    under more than one seed."""
    runs = {k: v for k, v in seed_runs(exp, evals).items() if len(v) > 1}
    if not runs:
        return []
    lines = ["| run | training seeds | mean SR | tasks with SR >= 0.9 | per seed |", "|---|---|---|---|---|"]
    for run, cells in runs.items():
        srs, tasks = [c[0] for c in cells], [float(c[1]) for c in cells]
        per_seed = ", ".join(f"{sr:.3f}" for sr in srs)
        lines.append(
            f"| {run} | {len(cells)} | {np.mean(srs):.3f} ± {np.std(srs):.3f} | "
            f"{np.mean(tasks):.1f} ± {np.std(tasks):.1f} | {per_seed} |"
        )
    return lines


def _per_task_table(evals: dict[str, dict], paper: dict, paper_cols: list[str]) -> list[str]:
    tasks = list(dict.fromkeys(r["task"] for ev in evals.values() for r in ev["rows"]))
    names = list(evals)
    head = names + [f"paper {v}" for v in paper_cols]
    lines = ["| task | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    by = {(n, r["task"]): r for n, ev in evals.items() for r in ev["rows"] if r["policy"] == "model"}
    for task in tasks:
        cells = [f"{by[(n, task)]['sr']:.1f}" if (n, task) in by else "" for n in names]
        cells += [f"{paper[v][task]['sr']:.1f}" if task in paper[v] else "" for v in paper_cols]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    cells = [f"**{np.mean([by[(n, t)]['sr'] for t in tasks if (n, t) in by]):.3f}**" for n in names]
    cells += [f"**{np.mean([paper[v][t]['sr'] for t in tasks if t in paper[v]]):.3f}**" for v in paper_cols]
    lines.append("| **mean** | " + " | ".join(cells) + " |")
    return lines


def few_shot_runs(exp, evals: dict[str, dict]) -> dict[str, dict[int, list[float]]]:
    """Method -> {expert episodes per task of the evaluated tasks in its training data (0 for
    a run that never saw them: zero-shot): the mean SR of each training seed's run}."""
    cells: dict[str, dict[int, list[float]]] = {}
    for name, ev in evals.items():
        t = exp.training(ev["training"])
        e = next(e for e in exp.evaluations if e.name == name)
        data = next(d for d in exp.datasets if d.name == t.data[0])
        n = data.episodes if data.tasks == e.tasks else 0
        sr = float(np.mean([r["sr"] for r in ev["rows"] if r["policy"] == "model"]))
        cells.setdefault(t.variant, {}).setdefault(n, []).append(sr)
    return cells


def few_shot_cells(exp, evals: dict[str, dict]) -> dict[str, dict[int, float]]:
    """`few_shot_runs` averaged over the training seeds."""
    return {m: {n: float(np.mean(v)) for n, v in by_n.items()} for m, by_n in few_shot_runs(exp, evals).items()}


def _mean_std(values: list[float]) -> str:
    """One run: its value; several: mean ± std over them (population std) and their count."""
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values):.3f} (n={len(values)})"


def _few_shot_table(exp, evals: dict[str, dict]) -> list[str]:
    """Mean SR by method (rows) and expert episodes per held-out task (columns)."""
    runs = few_shot_runs(exp, evals)
    sizes = sorted({n for by_n in runs.values() for n in by_n})
    lines = [
        "| method | " + " | ".join(f"{n} episodes / task" for n in sizes) + " |",
        "|---|" + "---|" * len(sizes),
    ]
    for m, by_n in runs.items():
        lines.append(f"| {m} | " + " | ".join(_mean_std(by_n[n]) if n in by_n else "" for n in sizes) + " |")
    return lines


def eval_groups(exp, evals: dict[str, dict]) -> dict[str, dict[str, dict]]:
    """Evaluations grouped by the expert data that scores them (one group a task set: ML45, then
    the held-out tasks), in the experiment's order."""
    groups: dict[str, dict[str, dict]] = {}
    for e in exp.evaluations:
        if e.name in evals:
            groups.setdefault(e.expert_data, {})[e.name] = evals[e.name]
    return groups


def main_group(exp) -> str:
    """The expert data of the experiment's main evaluations (its first): the training tasks."""
    return exp.evaluations[0].expert_data


def summary_markdown(exp, evals: dict[str, dict], budgets: dict[str, dict]) -> str:
    groups = eval_groups(exp, evals)
    main = groups.pop(main_group(exp), {})
    lines = [f"# {exp.name}", "", exp.description, ""]
    paper = paper_table()["methods"]
    if main:
        lines += _run_table(main, budgets)
        seeds = _seeds_table(exp, main)
        if seeds:
            lines += ["", "## Over training seeds", "", "Mean ± std (population) over each run's training seeds.", ""]
            lines += seeds
        # the paper's rows for the variants evaluated here (its numbers are with 224x224 images)
        variants = list(dict.fromkeys(exp.training(ev["training"]).variant for ev in main.values()))
        paper_cols = [v for v in variants if v in paper]
        lines += ["", "## SR per task", ""]
        lines += ["Paper columns: the DualMind appendix, Tables 7/8 (ML45 with 224x224 images).", ""]
        lines += _per_task_table(main, paper, paper_cols)
    for group in groups.values():
        tasks = list(dict.fromkeys(r["task"] for ev in group.values() for r in ev["rows"]))
        lines += [
            "",
            f"## Few-shot on held-out tasks ({', '.join(tasks)})",
            "",
            "Fine-tuned from the ML45 runs (DualMind, IL-only) or trained from random weights (Scratch) on "
            "that many expert episodes of each held-out task (0: the ML45 run as it is); steps and samples "
            "count the ML45 run too.",
            "",
        ]
        lines += _few_shot_table(exp, group) + [""] + _run_table(group, budgets) + [""]
        lines += _per_task_table(group, paper, [])
    return "\n".join(lines) + "\n"


def sr_series(evals: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Evaluation name -> {task: the model's SR}, for eval.plots.plot_sr_per_task."""
    return {name: {r["task"]: r["sr"] for r in ev["rows"] if r["policy"] == "model"} for name, ev in evals.items()}


EVAL_KEYS = ("rows", "means", "seeds", "tasks", "window", "backend", "policy_dtype")


def copy_evaluations(runner, out: str, keys=EVAL_KEYS) -> tuple[dict, dict, list[str]]:
    """Every finished evaluation as `<out>/<evaluation>.json` (its `keys`, with the training
    run's config and budget beside them) and its Markdown; returns (evaluation name -> that
    record, evaluation name -> budget, the paths written)."""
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
            config=runner_lib.describe(exp.training(e.training)),
            budget=b,
            **{k: ev[k] for k in keys if k in ev},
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
    return evals, budgets, written


def learning_curves(runner, out: str) -> list[str]:
    """`<out>/learning_curves.png` from every selected run's history.jsonl (none: nothing)."""
    runs = {
        t.name: history(os.path.join(runner.train_dir(t.name), "history.jsonl"))
        for t in runner._selected(runner.exp.trainings)
    }
    runs = {k: v for k, v in runs.items() if v}
    if not runs:
        return []
    path = os.path.join(out, "learning_curves.png")
    plot_learning_curves(runs, path)
    return [path]


def write_report(runner, out: str) -> list[str]:
    """Writes the report files for every finished evaluation; returns their paths."""
    exp = runner.exp
    evals, budgets, written = copy_evaluations(runner, out)
    if evals:
        path = os.path.join(out, "summary.md")
        _write_atomic(path, summary_markdown(exp, evals, budgets))
        written.append(path)
        for data, group in eval_groups(exp, evals).items():
            seeds = sorted({ev.get("seeds") for ev in group.values()} - {None})
            ylabel = f"success rate ({'/'.join(map(str, seeds))} seeds a task)" if seeds else "success rate"
            if data == main_group(exp):
                path = os.path.join(out, "sr_per_task.png")
                plot_sr_per_task(sr_series(group), path, title=f"Meta-World, {exp.name}: SR per task", ylabel=ylabel)
            else:
                tasks = {r["task"] for ev in group.values() for r in ev["rows"]}
                path = os.path.join(out, f"few_shot_{data}.png")
                runs = few_shot_runs(exp, group)
                plot_few_shot(
                    few_shot_cells(exp, group),
                    path,
                    errors={m: {n: float(np.std(v)) for n, v in by_n.items()} for m, by_n in runs.items()},
                    title=f"Meta-World, {exp.name}: few-shot on {len(tasks)} held-out task{'s' * (len(tasks) > 1)}",
                    ylabel="mean " + ylabel,
                )
            written.append(path)
    return written + learning_curves(runner, out)
