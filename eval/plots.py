"""Evaluation figures: Meta-World's success rate per task (eval.metaworld --plot and the
experiment reports) and ImageNav's SR and SPL by scene and difficulty (eval.habitat --plot).

Sizes are fixed in pixels by the data's shape (figure_size_*), so a figure's layout does not
depend on its labels' lengths.
"""

from __future__ import annotations

import os

import numpy as np

DPI = 100
BAR_SERIES_COLOURS = {"model": "tab:blue", "expert": "tab:green", "random": "tab:gray"}
MAX_LABELLED_BARS = 40  # more bars than this: no value labels (they would overlap)


def plot_path_beside(json_path: str | None) -> str:
    """An evaluator's --plot PNG: its --json path with .png for the suffix."""
    if not json_path:
        raise ValueError("--plot writes its PNG beside the --json file: give --json too")
    return os.path.splitext(json_path)[0] + ".png"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_size_sr_per_task(tasks: int, series: int) -> tuple[int, int]:
    """(width, height) in pixels of plot_sr_per_task's figure."""
    return max(640, 200 + int(24 * tasks * max(1, series) ** 0.5)), 460


def plot_sr_per_task(series: dict[str, dict[str, float]], path: str, *, title: str, ylabel: str) -> None:
    """Bars of the success rate per task, one colour per series (series name -> {task: SR});
    the legend gives each series' mean over its tasks."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(t for by_task in series.values() for t in by_task))
    w, h = figure_size_sr_per_task(len(tasks), len(series))
    fig, ax = plt.subplots(figsize=(w / DPI, h / DPI), dpi=DPI)
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(tasks))
    for i, (name, by_task) in enumerate(series.items()):
        mean = np.mean(list(by_task.values())) if by_task else float("nan")
        bars = ax.bar(
            x + i * width - 0.4 + width / 2,
            [by_task.get(t, np.nan) for t in tasks],
            width,
            label=f"{name} (mean {mean:.2f})",
            color=BAR_SERIES_COLOURS.get(name),
        )
        if len(tasks) * len(series) <= MAX_LABELLED_BARS:  # a zero bar is invisible without its number
            ax.bar_label(bars, fmt="%.2f", fontsize=6, padding=1)
    ax.set_xticks(
        x,
        [t.removesuffix("-v3") for t in tasks],
        rotation=90 if len(tasks) > 6 else 0,
        fontsize=7 if len(tasks) > 12 else 8,
    )
    ax.set_xlim(-0.6, len(tasks) - 0.4)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.08)
    ax.grid(axis="y", alpha=0.3, lw=0.5)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_few_shot(
    cells: dict[str, dict[int, float]],
    path: str,
    *,
    title: str,
    ylabel: str,
    errors: dict[str, dict[int, float]] | None = None,
    unit: str = "task",
) -> None:
    """Mean success rate against the number of demonstrations per task (or per `unit`: the
    maze's are scenes), one line per method
    (method -> {episodes per task: SR}), with error bars where `errors` gives them (e.g. the
    std over training seeds); the x axis is categorical (0, 10, 100, 1000 read as evenly
    spaced steps), each point labelled with its value."""
    plt = _pyplot()
    sizes = sorted({n for by_n in cells.values() for n in by_n})
    fig, ax = plt.subplots(figsize=(640 / DPI, 400 / DPI), dpi=DPI)
    for name, by_n in cells.items():
        xs = [sizes.index(n) for n in sorted(by_n)]
        ys = [by_n[n] for n in sorted(by_n)]
        err = [(errors or {}).get(name, {}).get(n, 0.0) for n in sorted(by_n)]
        ax.errorbar(xs, ys, yerr=err, marker="o", lw=1.5, capsize=3, label=name, color=BAR_SERIES_COLOURS.get(name))
        for x, y in zip(xs, ys):
            ax.annotate(f"{y:.2f}", (x, y), textcoords="offset points", xytext=(0, 5), ha="center", fontsize=7)
    ax.set_xticks(range(len(sizes)), [f"{n}" + (" (zero-shot)" if n == 0 else "") for n in sizes], fontsize=8)
    ax.set_xlabel(f"expert episodes per held-out {unit}")
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.08)
    ax.grid(alpha=0.3, lw=0.5)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, title="method")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_scaling(
    curves: dict[str, list[dict]],
    path: str,
    *,
    title: str,
    ylabel: str = "mean success rate",
    references: dict[str, dict] | None = None,
) -> None:
    """Success rate against the samples a run has seen (log axis), one colour per method
    (method -> points {samples, eval_sr, eval_std, val_sr}): the evaluation SR as a solid line
    with error bars where eval_std is given, the validation SR dashed where measured, and a
    method's reference point (`references`: method -> one point) as a square with its error bar."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(640 / DPI, 400 / DPI), dpi=DPI)
    for name, points in curves.items():
        points = sorted(points, key=lambda p: p["samples"])
        colour = BAR_SERIES_COLOURS.get(name)
        xs = [p["samples"] for p in points if p.get("eval_sr") is not None]
        ys = [p["eval_sr"] for p in points if p.get("eval_sr") is not None]
        err = [p.get("eval_std") or 0.0 for p in points if p.get("eval_sr") is not None]
        label = f"{name} (evaluation seeds)"
        line = ax.errorbar(xs, ys, yerr=err, marker="o", lw=1.5, capsize=3, label=label, color=colour)
        for x, y in zip(xs, ys):
            ax.annotate(f"{y:.2f}", (x, y), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=7)
        val = [(p["samples"], p["val_sr"]) for p in points if p.get("val_sr") is not None]
        if val:
            ax.plot(*zip(*val), ls="--", marker="x", lw=1, color=line[0].get_color(), label=f"{name} (validation)")
        ref = (references or {}).get(name)
        if ref:
            ax.errorbar(
                [ref["samples"]], [ref["eval_sr"]], yerr=[ref.get("eval_std") or 0.0], marker="s", ls="none",
                capsize=3, color=line[0].get_color(), mfc="none", label=f"{name} (reference runs)",
            )  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("training samples seen (all phases)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3, lw=0.5, which="both")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def sr_series_of_rows(rows: list[dict]) -> dict[str, dict[str, float]]:
    """eval.metaworld's rows (task, policy, sr, ...) -> policy -> {task: SR}."""
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        out.setdefault(r["policy"], {})[r["task"]] = r["sr"]
    return out


HABITAT_METRICS = (("success", "SR (success rate)"), ("spl", "SPL (success weighted by path length)"))


def figure_size_sr_spl(scenes: int, difficulties: int, policies: int) -> tuple[int, int]:
    """(width, height) in pixels of plot_sr_spl's figure."""
    column = max(260, 80 + int(22 * scenes * max(1, policies)))
    return 170 + column * difficulties, 80 + 260 * len(HABITAT_METRICS)


def plot_sr_spl(rows: list[dict], path: str, *, title: str) -> None:
    """eval.report.aggregate's rows (policy, scene, difficulty, success(_std), spl(_std)) as bars:
    one row of panels per metric, one column per difficulty, scenes along x, a bar per
    policy with the standard deviation over seeds as its error bar; the legend gives each
    policy's mean over every scene and difficulty."""
    plt = _pyplot()
    detail = [r for r in rows if r["scene"] != "overall"]
    overall = {r["policy"]: r for r in rows if r["scene"] == "overall"}
    policies = list(dict.fromkeys(r["policy"] for r in detail))
    scenes = list(dict.fromkeys(r["scene"] for r in detail))
    difficulties = list(dict.fromkeys(r["difficulty"] for r in detail))
    by = {(r["policy"], r["scene"], r["difficulty"]): r for r in detail}
    w, h = figure_size_sr_spl(len(scenes), len(difficulties), len(policies))
    fig, axes = plt.subplots(
        len(HABITAT_METRICS), len(difficulties), figsize=(w / DPI, h / DPI), dpi=DPI, squeeze=False, sharey=True
    )
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(scenes))
    for row, (metric, label) in enumerate(HABITAT_METRICS):
        for col, difficulty in enumerate(difficulties):
            ax = axes[row, col]
            for i, pol in enumerate(policies):
                cells = [by.get((pol, s, difficulty)) for s in scenes]
                bars = ax.bar(
                    x + i * width - 0.4 + width / 2,
                    [c[metric] if c else np.nan for c in cells],
                    width,
                    yerr=[c[f"{metric}_std"] if c else 0.0 for c in cells],
                    capsize=2,
                    color=BAR_SERIES_COLOURS.get(pol),
                    label=_policy_label(pol, overall.get(pol)),
                )
                if len(scenes) * len(policies) <= MAX_LABELLED_BARS // 2:
                    ax.bar_label(bars, fmt="%.2f", fontsize=5, padding=1)
            ax.set_xticks(x, scenes, fontsize=8)
            ax.set_ylim(0, 1.1)
            ax.grid(axis="y", alpha=0.3, lw=0.5)
            if row == 0:
                ax.set_title(f"{difficulty} episodes", fontsize=9)
            if col == 0:
                ax.set_ylabel(label, fontsize=8)
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _policy_label(policy: str, overall: dict | None) -> str:
    if overall is None:
        return policy
    return f"{policy}\n(all episodes: SR {overall['success']:.2f}, SPL {overall['spl']:.2f})"
