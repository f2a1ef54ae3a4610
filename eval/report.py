"""Result tables: per-episode records -> mean +- std over seeds, printed, JSON and Markdown.

A record is a dict with group keys (e.g. policy, scene, difficulty), a `seed`, and metric
values (e.g. success, spl). For each group, each seed's metric is the mean over its
episodes; the table shows the mean and the standard deviation of those per-seed means
(paper Table 6: 3 seeds x 100 episodes per scene and difficulty).
"""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np


def aggregate(records: list[dict], group_keys: tuple[str, ...], metrics: tuple[str, ...]) -> list[dict]:
    """One row per distinct group (and one 'overall' row per leading key), in first-seen order."""
    by_group: dict[tuple, dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        by_group[tuple(r[k] for k in group_keys)][r["seed"]].append(r)
    overall: dict[tuple, dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        overall[(r[group_keys[0]],) + ("overall",) * (len(group_keys) - 1)][r["seed"]].append(r)

    def row(key, seeds):
        out = dict(zip(group_keys, key))
        out["episodes"] = sum(len(v) for v in seeds.values())
        out["seeds"] = len(seeds)
        for m in metrics:
            per_seed = np.array([np.mean([float(e[m]) for e in eps]) for eps in seeds.values()])
            out[m] = float(per_seed.mean())
            out[f"{m}_std"] = float(per_seed.std()) if len(per_seed) > 1 else 0.0
        return out

    rows = []
    leads = list(dict.fromkeys(k[0] for k in by_group))
    for lead in leads:
        rows += [row(k, v) for k, v in by_group.items() if k[0] == lead]
        rows += [row(k, v) for k, v in overall.items() if k[0] == lead]
    return rows


def overall_row(rows: list[dict], policy: str = "model") -> dict | None:
    """The row over every scene and band of `policy` in an ImageNav table (eval.habitat's
    rows), or None."""
    return next((r for r in rows if r["policy"] == policy and r["scene"] == "overall"), None)


def markdown(rows: list[dict], group_keys: tuple[str, ...], metrics: tuple[str, ...], title: str = "") -> str:
    head = list(group_keys) + [m.upper() for m in metrics] + ["episodes"]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r[k]) for k in group_keys]
        cells += [f"{r[m]:.3f} ± {r[m + '_std']:.3f}" for m in metrics]
        cells.append(str(r["episodes"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write(
    rows: list[dict],
    *,
    json_path: str | None,
    markdown_path: str | None,
    group_keys,
    metrics,
    extra: dict | None = None,
    title: str = "",
) -> None:
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"rows": rows, **(extra or {})}, f, indent=1)
    if markdown_path:
        with open(markdown_path, "w") as f:
            f.write(markdown(rows, group_keys, metrics, title))
