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


def plot_sr_per_task(evals: dict[str, dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for ev in evals.values() for r in ev["rows"]))
    names = list(evals)
    width = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.32 * len(tasks) * max(1, len(names)) ** 0.5 + 2), 4.2))
    x = np.arange(len(tasks))
    for i, n in enumerate(names):
        by = {r["task"]: r["sr"] for r in evals[n]["rows"] if r["policy"] == "model"}
        mean = np.mean(list(by.values())) if by else float("nan")
        ax.bar(
            x + i * width - 0.4 + width / 2, [by.get(t, np.nan) for t in tasks], width, label=f"{n} (mean {mean:.2f})"
        )
    ax.set_xticks(x, [t.removesuffix("-v3") for t in tasks], rotation=90, fontsize=7)
    ax.set_ylabel("success rate (10 seeds)" if evals else "success rate")
    ax.set_ylim(0, 1.05)
    ax.set_title("Meta-World: success rate per task", loc="left")
    ax.legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=max(1, len(names)), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_learning_curves(runs: dict[str, list[dict]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    skip = {"step", "epoch", "lr", "grad_norm"}
    terms = sorted({k for h in runs.values() for m in h for k in m if k not in skip})
    panels = terms + ["lr", "grad_norm"]
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    colors = {name: f"C{i}" for i, name in enumerate(runs)}  # one colour per run in every panel
    for ax, key in zip(axes.flat, panels):
        for name, h in runs.items():
            pts = [(m["step"], m[key]) for m in h if key in m]
            if pts:
                s, v = zip(*pts)
                ax.plot(s, v, label=name, lw=1, color=colors[name])
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("gradient step", fontsize=8)
        if key != "lr":
            ax.set_yscale("log")
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=c, lw=2) for c in colors.values()]
    fig.legend(handles, list(colors), loc="upper center", ncol=len(colors), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=100)
    plt.close(fig)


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
            **{k: ev[k] for k in ("rows", "means", "seeds", "tasks", "window", "backend") if k in ev},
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
        plot_sr_per_task(evals, path)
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
