"""Learning curves from training runs' `history.jsonl`, as one PNG.

    python -m train.plot runs/p1 runs/p2 [--out curves.png] [--names "Phase I" "Phase II"]

One panel per logged quantity, every run a line in it: the total loss and each objective's
term (log scale), the action-token accuracies, the learning rate and the gradient norm
(log scale), all against the run's own gradient step. A workdir is the `--workdir` of
train.phase1 / train.phase2 (experiments' runs are under `<workdir>/train/<name>`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HISTORY_FILE = "history.jsonl"
# history.jsonl's bookkeeping fields, not curves
NOT_CURVES = ("step", "epoch")
PANEL_WIDTH_PX, PANEL_HEIGHT_PX, DPI = 420, 300, 100
MAX_COLUMNS = 3
# panel titles (a key not named here is titled by itself)
TITLES = {
    "loss": "total loss (mean of the terms)",
    "loss_bc": "behaviour cloning (cross-entropy, nats)",
    "loss_forward": "forward dynamics (MSE of next embeddings)",
    "loss_inverse": "inverse dynamics (cross-entropy, nats)",
    "loss_hindsight": "masked hindsight control (cross-entropy, nats)",
    "bc_acc": "behaviour cloning: action-token accuracy",
    "inverse_acc": "inverse dynamics: action-token accuracy",
    "hindsight_acc": "masked hindsight: action-token accuracy",
    "lr": "learning rate",
    "grad_norm": "gradient norm (global L2, trained parameters)",
}


def read_history(workdir: str) -> list[dict]:
    """The logged steps of a run, in the order they were written (a resumed run's repeated
    steps included: the last record of a step is the one that counts)."""
    path = os.path.join(workdir, HISTORY_FILE)
    if not os.path.isfile(path):
        raise ValueError(f"{workdir}: no {HISTORY_FILE} (made by python -m train.phase1 / train.phase2 --workdir)")
    with open(path) as f:
        records = [json.loads(line) for line in f if line.strip()]
    if not records:
        raise ValueError(f"{path} is empty: the run has logged no step yet")
    return records


def panel_keys(runs: dict[str, list[dict]]) -> list[str]:
    """The quantities the runs logged, in panel order: losses (total first), accuracies,
    then the learning rate and the gradient norm."""
    keys = {k for history in runs.values() for record in history for k in record if k not in NOT_CURVES}
    losses = sorted(k for k in keys if k.startswith("loss_"))
    accuracies = sorted(k for k in keys if k.endswith("_acc"))
    others = sorted(keys - set(losses) - set(accuracies) - {"loss", "lr", "grad_norm"})
    first, last = [k for k in ("loss",) if k in keys], [k for k in ("lr", "grad_norm") if k in keys]
    return first + losses + accuracies + others + last


def figure_grid(panels: int) -> tuple[int, int]:
    """(rows, columns) of a figure of `panels` panels."""
    cols = max(1, min(MAX_COLUMNS, panels))
    return -(-panels // cols), cols


def plot_learning_curves(runs: dict[str, list[dict]], path: str, title: str | None = None) -> None:
    """One PNG of every run's curves (run name -> its history records), PANEL_WIDTH_PX x
    PANEL_HEIGHT_PX pixels a panel, MAX_COLUMNS panels a row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = panel_keys(runs)
    if not panels:
        raise ValueError("the runs' histories hold no curves")
    rows, cols = figure_grid(len(panels))
    fig, axes = plt.subplots(
        rows, cols, figsize=(cols * PANEL_WIDTH_PX / DPI, rows * PANEL_HEIGHT_PX / DPI), dpi=DPI, squeeze=False
    )
    colours = {name: f"C{i % 10}" for i, name in enumerate(runs)}  # a run keeps its colour in every panel
    for ax, key in zip(axes.flat, panels):
        for name, history in runs.items():
            last = {r["step"]: r[key] for r in history if key in r}  # a resumed step: its last record
            if last:
                steps = sorted(last)
                marker = "." if len(steps) < 30 else None
                ax.plot(steps, [last[s] for s in steps], color=colours[name], lw=1.2, marker=marker)
        ax.set_title(TITLES.get(key, key), fontsize=9)
        ax.set_xlabel("gradient step", fontsize=8)
        if key.endswith("_acc"):
            ax.set_ylim(-0.02, 1.02)
        elif key == "lr":  # from zero, so a constant rate reads as one
            from matplotlib.ticker import FormatStrFormatter

            top = max(r[key] for h in runs.values() for r in h if key in r)
            ax.set_ylim(0, 1.15 * top if top > 0 else 1.0)
            ax.yaxis.set_major_formatter(FormatStrFormatter("%.1e"))
        elif all(r[key] > 0 for h in runs.values() for r in h if key in r):
            ax.set_yscale("log")
        ax.tick_params(which="both", labelsize=7)
        ax.grid(alpha=0.3, lw=0.5)
    spare = list(axes.flat)[len(panels) :]
    for ax in spare:
        ax.axis("off")
    if len(runs) > 1:  # one legend: in a spare panel, else in the first
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color=colours[n], lw=1.2, label=n) for n in runs]
        where = spare[0] if spare else axes.flat[0]
        where.legend(handles=handles, fontsize=8 if spare else 7, loc="center" if spare else "best", title="run")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def run_names(workdirs: list[str]) -> list[str]:
    """Each workdir's last path component, with its parent where two would read the same."""
    names = [os.path.basename(os.path.normpath(w)) for w in workdirs]
    if len(set(names)) < len(names):
        names = [os.path.join(*os.path.normpath(w).split(os.sep)[-2:]) for w in workdirs]
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m train.plot",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python -m train.plot runs/p1 runs/p2 --names 'Phase I' 'Phase II' --out curves.png",
    )
    ap.add_argument("workdirs", nargs="+", metavar="WORKDIR", help="training workdirs holding history.jsonl")
    ap.add_argument("--out", default=None, help="the PNG (default: WORKDIR/learning_curves.png of the first)")
    ap.add_argument("--names", nargs="+", default=None, help="legend names, one a workdir (default: folder names)")
    ap.add_argument("--title", default=None, help="a title above the panels")
    args = ap.parse_args(argv)
    try:
        names = args.names or run_names(args.workdirs)
        if len(names) != len(args.workdirs):
            raise ValueError(f"--names gives {len(names)} names for {len(args.workdirs)} workdirs")
        runs = {name: read_history(w) for name, w in zip(names, args.workdirs)}
        out = args.out or os.path.join(args.workdirs[0], "learning_curves.png")
        plot_learning_curves(runs, out, args.title)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"learning curves of {len(runs)} run(s) -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
