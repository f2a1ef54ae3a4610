"""Meta-World's metrics and report: the expert return and score (GATO's), the expert returns of
a collection, the rows of an evaluation's results (paper Tables 7/8 layout), their means and
the written record and table."""

from __future__ import annotations

import json
import os

import numpy as np

DEFAULT_WINDOW = 100


def expert_return(returns, window: int = DEFAULT_WINDOW) -> float:
    """GATO's expert return: max over j of mean(R_j .. R_{j+W-1}) over the expert episodes in
    collection order (all of them when there are fewer than W)."""
    r = np.asarray(returns, np.float64)
    if r.size == 0:
        raise ValueError("no expert returns")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    w = min(window, r.size)
    csum = np.concatenate([[0.0], np.cumsum(r)])
    return float(((csum[w:] - csum[:-w]) / w).max())


def expert_score(agent_return: float, reference: float) -> float:
    return float(agent_return / reference) if reference > 0 else float("nan")


def expert_returns_from_data(path: str) -> dict[str, list[float]]:
    """Per task, the full-horizon returns of the collection's expert episodes in collection
    order (`full_returns` of the envs.metaworld.collect progress file), from a dataset folder
    or from a JSON file {task: [returns]} (a shipped checkpoint's `expert_returns.json`)."""
    from envs.metaworld.collect import PROGRESS_FILE, load_progress

    if os.path.isfile(path):
        try:
            with open(path) as f:
                table = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: unreadable expert returns ({e})") from e
        if not isinstance(table, dict) or not all(isinstance(v, list) for v in table.values()):
            raise ValueError(f"{path}: expected a JSON object of task -> list of full-horizon returns")
        return table
    if not os.path.exists(os.path.join(path, PROGRESS_FILE)):
        raise ValueError(f"{path}: no {PROGRESS_FILE} (made by python -m envs.metaworld.collect)")
    progress = load_progress(path)
    missing = [task for task, p in progress.items() if "full_returns" not in p]
    if missing:
        raise ValueError(
            f"{path}: its {PROGRESS_FILE} has no full-horizon expert returns (full_returns) for "
            f"{', '.join(missing)}, so its returns are not comparable with the evaluation's "
            f"500-step ones: recollect the dataset with python -m envs.metaworld.collect"
        )
    return {task: p["full_returns"] for task, p in progress.items()}


def rows_of(tasks, policies, results: dict, episodes: int, expert_data: dict | None, window: int) -> list[dict]:
    """Rows (task, policy, sr, ret, expert_score, ...) of `results` (policy name -> task ->
    run_tasks' per-seed arrays) for every task and policy name; a task's expert score is
    against the expert data's returns where it has them, else against results["expert"]."""
    rows = []
    for name in tasks:
        if expert_data and expert_data.get(name):
            ref = expert_return(expert_data[name], window)
        else:
            ref = expert_return(results["expert"][name]["ret"], window)
        for p in policies:
            r = results[p][name]
            rows.append(
                dict(
                    task=name,
                    policy=p,
                    sr=float(r["success"].mean()),
                    ret=float(r["ret"].mean()),
                    expert_score=expert_score(float(r["ret"].mean()), ref),
                    expert_return=ref,
                    episodes=episodes,
                    per_seed=dict(
                        success=r["success"].tolist(),
                        ret=r["ret"].tolist(),
                        length=r["length"].tolist(),
                        first_success=r["first_success"].tolist(),
                    ),
                )
            )
    return rows


def means(rows: list[dict]) -> dict[str, dict]:
    out = {}
    for pol in dict.fromkeys(r["policy"] for r in rows):
        rs = [r for r in rows if r["policy"] == pol]
        out[pol] = dict(
            sr=float(np.mean([r["sr"] for r in rs])),
            expert_score=float(np.nanmean([r["expert_score"] for r in rs])),
            tasks=len(rs),
        )
    return out


def markdown(rows: list[dict], title: str = "") -> str:
    """Tables 7/8 layout: one row per task, SR / full-horizon return / expert score per policy."""
    pols = list(dict.fromkeys(r["policy"] for r in rows))
    by = {(r["task"], r["policy"]): r for r in rows}
    head = ["task"] + [f"{p} {m}" for p in pols for m in ("SR", "return (500 steps)", "score")]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in dict.fromkeys(r["task"] for r in rows):
        cells = [task]
        for p in pols:
            r = by[(task, p)]
            cells += [f"{r['sr']:.1f}", f"{r['ret']:.1f}", f"{r['expert_score']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    m = means(rows)
    cells = ["**mean**"]
    for p in pols:
        cells += [f"**{m[p]['sr']:.3f}**", "", f"**{m[p]['expert_score']:.2f}**"]
    lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write(config, rows: list[dict], seconds: float, *, json_path=None, markdown_path=None) -> str:
    """The evaluation's record (`json_path`: rows, means and the settings that made them) and
    table (`markdown_path`); returns the table."""
    from envs.metaworld import registry

    names = registry.resolve(config.tasks)
    which = "" if config.variations == "eval" else f" {config.variations}"
    title = (
        f"Meta-World: {len(names)} tasks x {config.seeds}{which} seeds, full-horizon returns (500 steps), "
        f"{config.backend} backend, expert window W={config.window}"
    )
    text = markdown(rows, title)
    if markdown_path:
        with open(markdown_path, "w") as f:
            f.write(text)
    if json_path:
        record = dict(
            rows=rows,
            means=means(rows),
            seconds=seconds,
            window=config.window,
            backend=config.backend,
            checkpoint=config.checkpoint or "none",
            tasks=list(names),
            seeds=config.seeds,
            variations=config.variations,
            policy_dtype="bfloat16" if config.bf16 else "float32",
        )
        with open(json_path, "w") as f:
            json.dump(record, f, indent=1)
    return text
