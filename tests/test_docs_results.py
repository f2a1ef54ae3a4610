"""Every table of numbers in docs/results.md and the README agrees with the JSON it comes from.

Each table is found by its header. A checked table names, row by row, the result files that
give its numbers, and every number of a checked cell must be that value as the doc rounds it
(the doc's own number of decimals). A table that has no JSON source says why in UNSOURCED, so
a new table, or a new row of a checked one, fails here until its source is named.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MW = "results/metaworld_state"
MAZE = "results/maze_nav"
REMEDIES = "results/maze_remedies"
DATA = "docs/data"


@dataclass(frozen=True)
class Table:
    path: str
    line: int
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]

    @property
    def title(self) -> str:
        return " | ".join(self.header)


def split_row(line: str) -> tuple[str, ...]:
    return tuple(cell.strip() for cell in line.strip().strip("|").split("|"))


def read_tables(path: str, text: str | None = None) -> list[Table]:
    """The Markdown tables of a file: header, then body rows (past the |---| line)."""
    if text is None:
        with open(os.path.join(ROOT, path), encoding="utf-8") as f:
            text = f.read()
    tables, block, start = [], [], 0
    for n, line in enumerate(text.splitlines() + [""], 1):
        if line.startswith("|"):
            start = start or n
            block.append(split_row(line))
        elif block:
            tables.append(Table(path, start, block[0], tuple(block[2:])))
            block, start = [], 0
    return tables


def plain(cell: str) -> str:
    """A cell without its emphasis and code marks."""
    return re.sub(r"[*`]", "", cell).strip()


NUMBER = re.compile(r"\d{1,3}(?:,\d{3})+(?:\.\d+)?|\d+(?:\.\d+)?")


def numbers(cell: str) -> list[str]:
    """The numbers written in a cell, thousands separators dropped."""
    return [m.replace(",", "") for m in NUMBER.findall(cell)]


def disagreement(cell: str, expected: tuple) -> str | None:
    """None where the cell's first numbers are `expected` (None: a place not checked) as the
    cell rounds them; else what it should say."""
    found = numbers(cell)
    if len(found) < len(expected):
        return f"{cell!r} holds {len(found)} numbers, the JSON gives {len(expected)}"
    want = []
    for token, value in zip(found, expected):
        decimals = len(token.split(".")[1]) if "." in token else 0
        want.append(token if value is None else f"{value:.{decimals}f}")
    return None if want == found[: len(expected)] else f"{cell!r}: the JSON gives {', '.join(want)}"


@cache
def load(path: str):
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        return json.load(f)


def ev(folder: str, name: str) -> dict:
    return load(f"{folder}/{name}.json")


# -- Meta-World: eval.metaworld's per-task rows -------------------------------------------------


def mw_rows(name: str) -> list[dict]:
    return [r for r in ev(MW, name)["rows"] if r["policy"] == "model"]


def mw_sr(name: str) -> float:
    return float(np.mean([r["sr"] for r in mw_rows(name)]))


def mw_solved(name: str) -> int:
    return sum(r["sr"] >= 0.9 for r in mw_rows(name))


def mw_score(name: str) -> float:
    return float(np.nanmean([r["expert_score"] for r in mw_rows(name)]))


def chain(folder: str, name: str, key: str) -> list[float]:
    """A budget's `key` per run of its chain, the first-trained run (Phase I) first."""
    return [c[key] for c in reversed(ev(folder, name)["budget"]["chain"])]


def total_minutes(folder: str, name: str) -> float:
    return ev(folder, name)["budget"]["total_seconds"] / 60


def paper_sr(variant: str) -> float:
    paper = load("experiments/paper_metaworld_ml45.json")["methods"][variant]
    tasks = {r["task"] for r in mw_rows("dualmind_eval")}
    return float(np.mean([paper[t]["sr"] for t in tasks if t in paper]))


def mw_ml45_one(name: str, paper: str | None, wall: bool = True) -> dict[int, tuple]:
    rows = mw_rows(name)
    cells = {
        1: (mw_sr(name),),
        2: (mw_solved(name), len(rows)),
        3: (mw_score(name),),
        4: tuple(chain(MW, name, "steps")),
    }
    if wall:
        cells[5] = tuple(s / 60 for s in chain(MW, name, "seconds"))
    if paper:
        cells[6] = (paper_sr(paper),)
    return cells


IMAGE = "results/metaworld_image/2026-12-24_h200/results"


def mw_image(name: str) -> dict[int, tuple]:
    """A row of the GPU image run's table: its evaluation, steps and the paper's mean."""
    rows = [r for r in ev(IMAGE, name)["rows"] if r["policy"] == "model"]
    return {
        1: (float(np.mean([r["sr"] for r in rows])),),
        2: (sum(r["sr"] >= 0.9 for r in rows), len(rows)),
        3: (float(np.nanmean([r["expert_score"] for r in rows])),),
        4: tuple(chain(IMAGE, name, "steps")),
        5: (paper_sr("dualmind"),),
    }


MW_IMAGE = {"DualMind, Phase I then Phase II (blocks trained), text prompts": "dualmind_eval"}


def mw_ml45_seeds(names: list[str], paper: str) -> dict[int, tuple]:
    srs = [mw_sr(n) for n in names]
    solved = [float(mw_solved(n)) for n in names]
    return {
        1: (np.mean(srs), np.std(srs)),
        2: (np.mean(solved), np.std(solved)),
        3: (np.mean([mw_score(n) for n in names]),),
        6: (paper_sr(paper),),
    }


MW_ML45 = {
    "DualMind, causal blocks frozen in Phase II (dualmind)": lambda: mw_ml45_one("dualmind_eval", "dualmind"),
    "DualMind, causal blocks trained in Phase II (dualmind_blocks, the default)": lambda: mw_ml45_one(
        "dualmind_blocks_eval", "dualmind"
    ),
    "IL-only": lambda: mw_ml45_one("il_only_eval", "il_only"),
    # its wall time in the summary counts a pause; the text gives the steps' own
    "Jointly (Phase I's objectives and BC together, from scratch)": lambda: mw_ml45_one(
        "jointly_eval", "jointly", wall=False
    ),
    "SMART-only (Phase I's objectives alone, from scratch; acts through the hindsight head)": lambda: mw_ml45_one(
        "smart_only_eval", "smart_only"
    ),
    "GATO-CT (BC from scratch, the prompt as a prefix instead of cross-attention)": lambda: mw_ml45_one(
        "gato_ct_eval", None
    ),
    "IL-only, training seed 1 (il_only_s1)": lambda: mw_ml45_one("il_only_s1_eval", None),
    "DualMind (dualmind_blocks), training seed 1 (dualmind_blocks_s1, with its own Phase I dualmind_p1_s1)": (
        lambda: mw_ml45_one("dualmind_blocks_s1_eval", None)
    ),
    "IL-only, training seed 2 (il_only_s2)": lambda: mw_ml45_one("il_only_s2_eval", None),
    "DualMind (dualmind_blocks), training seed 2 (dualmind_blocks_s2, with its own Phase I dualmind_p1_s2)": (
        lambda: mw_ml45_one("dualmind_blocks_s2_eval", None)
    ),
    "IL-only over training seeds 0, 1 and 2": lambda: mw_ml45_seeds(
        ["il_only_eval", "il_only_s1_eval", "il_only_s2_eval"], "il_only"
    ),
    "DualMind (dualmind_blocks) over training seeds 0, 1 and 2": lambda: mw_ml45_seeds(
        ["dualmind_blocks_eval", "dualmind_blocks_s1_eval", "dualmind_blocks_s2_eval"], "dualmind"
    ),
}

METHODS = {"DualMind": "dualmind", "IL-only": "il_only", "Scratch": "scratch"}


def mw_few_shot(label: str) -> dict[int, tuple]:
    m = METHODS[label]
    cells = {} if m == "scratch" else {1: (mw_sr(f"ood0_{m}_eval"),)}
    for col, n in ((2, 10), (3, 100), (4, 1000)):
        srs = [mw_sr(f"ood{n}_{m}{seed}_eval") for seed in ("", "_s1")]
        cells[col] = (np.mean(srs), np.std(srs))
    return cells


SCALING = "results/metaworld_scaling"
SCALING_METHODS = {"IL-only": "il_only", "DualMind": "dualmind"}


def scaling_point(row: tuple[str, ...]) -> dict[int, tuple]:
    """A budget's row of the scaling study: its point in scaling.json, found by method and steps."""
    method = SCALING_METHODS[plain(row[0])]
    steps = int(numbers(row[1])[0])
    p = next(p for p in load(f"{SCALING}/scaling.json")["methods"][method] if p["steps"] == steps)
    cells = {2: (p["samples"],), 4: (p["eval_sr"],) + ((p["eval_std"],) if "eval_std" in p else ())}
    cells[5] = (p["eval_solved"], 45)
    cells[6] = (p["train_seconds"] / 60,)
    if "val_sr" in p:
        cells[3] = (p["val_sr"],)
    return cells


def scaling_sweep(row: tuple[str, ...]) -> dict[int, tuple]:
    """A setting's row of the sweep: its validation SR in scaling.json."""
    method = SCALING_METHODS[plain(row[0])]
    lr, batch, steps = float(plain(row[1])), int(plain(row[2])), int(plain(row[3]).replace(",", ""))
    found = load(f"{SCALING}/scaling.json")["sweep"][method]
    r = next(r for r in found["settings"] if (r["lr"], r["batch"], r["steps"]) == (lr, batch, steps))
    return {4: (r["samples"],), 5: (r["val_sr"],)}


# -- the maze: eval.habitat's rows, eval.prompt_use's accuracies ------------------------------


def overall(folder: str, name: str, policy: str = "model") -> dict:
    return next(r for r in ev(folder, name)["rows"] if r["scene"] == "overall" and r["policy"] == policy)


def nav_one(name: str, policy: str = "model") -> dict[int, tuple]:
    r = overall(MAZE, name, policy)
    cells = {
        1: (r["success"],),
        2: (r["spl"],),
        3: (r["distance_to_goal"],),
        4: (r["stopped"],),
        5: (r["steps"],),
    }
    if policy == "model":
        cells[6] = (total_minutes(MAZE, name),)
    return cells


def nav_seeds(run: str) -> dict[int, tuple]:
    rows = [overall(MAZE, n) for n in (f"{run}_eval", f"{run}_s1_eval")]
    return {
        k: (np.mean([r[key] for r in rows]), np.std([r[key] for r in rows])) for k, key in ((1, "success"), (2, "spl"))
    }


NAV_MAIN = {
    "DualMind (500 Phase I + 2,500 Phase II steps), training seed 0": lambda: nav_one("dualmind_eval"),
    "DualMind, training seed 1": lambda: nav_one("dualmind_s1_eval"),
    "DualMind over seeds 0 and 1": lambda: nav_seeds("dualmind"),
    "IL-only (3,000 steps), training seed 0": lambda: nav_one("il_only_eval"),
    "IL-only, training seed 1": lambda: nav_one("il_only_s1_eval"),
    "IL-only over seeds 0 and 1": lambda: nav_seeds("il_only"),
    "SMART-only (3,000 steps; acts through the hindsight head)": lambda: nav_one("smart_only_eval"),
    "Jointly (3,000 steps; Phase I's objectives and BC together, from scratch)": lambda: nav_one("jointly_eval"),
    "expert": lambda: nav_one("dualmind_eval", "expert"),
    "random": lambda: nav_one("dualmind_eval", "random"),
    "control: DualMind, the goal's distance and bearing in the state vector, training seed 0": lambda: nav_one(
        "dualmind_pointgoal_eval"
    ),
    "control: the same, training seed 1": lambda: nav_one("dualmind_pointgoal_s1_eval"),
    "control over seeds 0 and 1": lambda: nav_seeds("dualmind_pointgoal"),
    "remedy: DualMind from the goal image alone, the goal's distance and bearing a Phase II training target "
    "only (hidden from the policy; dualmind_privileged), training seed 0": lambda: nav_one("dualmind_privileged_eval"),
}


def nav_ablation(row: tuple[str, ...]) -> dict[int, tuple]:
    """An ablation row, found by its run column: both training seeds' evaluations."""
    names = [f"{plain(row[1])}_eval", f"{plain(row[1])}_s1_eval"]
    rows = [overall(MAZE, n) for n in names]
    sr, spl = [r["success"] for r in rows], [r["spl"] for r in rows]
    return {
        2: tuple(sr),
        3: (np.mean(sr), np.std(sr)),
        4: (np.mean(spl), np.std(spl)),
        5: tuple(r["steps"] for r in rows),
        6: tuple(total_minutes(MAZE, n) for n in names),
    }


def nav_few_shot(label: str) -> dict[int, tuple]:
    m = METHODS[label.split(",")[0]]
    cells = {}
    for col, n in ((1, 0), (2, 10), (3, 100), (4, 1000)):
        name = f"ood{n}_{m}_eval"
        if os.path.exists(os.path.join(ROOT, MAZE, f"{name}.json")):
            r = overall(MAZE, name)
            cells[col] = (r["success"], r["spl"])
    return cells


# (run, actions) -> the evaluation that gives the goal-fusion table's row
FUSION_EVALS = {
    ("dualmind", "sampled"): "dualmind_decoy_eval",
    ("dualmind_early", "sampled"): "dualmind_early_eval",
    ("dualmind_film", "sampled"): "dualmind_film_eval",
    ("il_only_early", "sampled"): "il_only_early_eval",
    ("dualmind_early", "greedy"): "dualmind_early_greedy_10ep",
    ("dualmind_film", "greedy"): "dualmind_film_greedy_10ep",
    ("il_only_early", "greedy"): "il_only_early_greedy_eval",
}


def fusion(row: tuple[str, ...]) -> dict[int, tuple]:
    name = FUSION_EVALS[plain(row[1]), plain(row[2])]
    own, decoy = overall(MAZE, name), overall(MAZE, name, "model (decoy goals)")
    episodes = sum(r["episodes"] for r in ev(MAZE, name)["rows"] if r["policy"] == "model" and r["scene"] != "overall")
    return {
        3: (episodes,),
        4: (own["success"],),
        5: (own["spl"],),
        6: (decoy["success"],),
        7: (own["stopped"],),
        8: (own["steps"],),
    }


def remedy(label: str) -> dict[int, tuple]:
    """A maze_remedies variant (the label's first word): its closed-loop rows, its
    teacher-forced accuracies and its data's episodes per scene."""
    v = label.split()[0]
    tf = ev(REMEDIES, f"{v}.prompt_use")
    episodes = int(re.search(r"_e(\d+)_", tf["data"][0]).group(1))
    return {
        1: (episodes,),
        2: (None, ev(REMEDIES, v)["step"]),
        3: (overall(REMEDIES, v)["success"],),
        4: (overall(REMEDIES, v, "model (decoy goals)")["success"],),
        5: (overall(REMEDIES, v)["stopped"],),
        6: tuple(tf["rows"][p]["accuracy"] for p in ("own", "other", "blank")),
    }


LOCALISE_HEADER = (
    "scenes | scene | pixels 64x64 | pixels 224x224 | encoder ViT tokens (the prompt) | "
    "encoder image tokens (the observation) | chance"
)
LOCALISE_METHODS = ("pixels 64x64", "pixels 224x224", "encoder ViT tokens", "encoder image tokens")


def localise(row: tuple[str, ...]) -> dict[int, tuple]:
    """eval.maze_localise's hit rates: results/maze_nav/localise/<scenes>.json, a scene's or all four's."""
    found = load(f"results/maze_nav/localise/{plain(row[0])}.json")
    scene = plain(row[1])
    if scene == "all four":
        rates = [found["overall"][m] for m in LOCALISE_METHODS] + [found["overall_chance"]]
    else:
        one = found["scenes"][scene]
        rates = [one["methods"][m]["hit_rate"] for m in LOCALISE_METHODS] + [one["chance"]]
    return {2 + i: (r,) for i, r in enumerate(rates)}


PROMPTS = {"own goal": "own", "another window's goal": "other", "blank goal": "blank"}
ACTIONS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")


def prompt_use(row: tuple[str, ...]) -> dict[int, tuple]:
    by_action = ev(MAZE, f"{METHODS[row[0]]}.prompt_use")["rows"][PROMPTS[row[1]]]["by_action"]
    return {2 + k: (by_action[a]["accuracy"],) for k, a in enumerate(ACTIONS)}


def prompt_use_header(header: tuple[str, ...]) -> list[str]:
    """The header's step counts are the scored steps of each action, the same for both runs."""
    problems = []
    for m in ("dualmind", "il_only"):
        by_action = ev(MAZE, f"{m}.prompt_use")["rows"]["own"]["by_action"]
        for k, a in enumerate(ACTIONS):
            bad = disagreement(header[2 + k], (by_action[a]["steps"],))
            if bad:
                problems.append(f"header, {m}: {bad}")
    return problems


# -- README's speed table: the benchmark files under docs/data ---------------------------------


def train_step(phase: int, attention: str, gelu: str) -> tuple:
    r = next(
        r
        for r in load(f"{DATA}/train_step_h100_2026-12-12.json")["rows"]
        if (r["phase"], r["attention"], r["gelu"]) == (phase, attention, gelu)
    )
    return (r["step_ms"], r["samples_per_s"], 100 * r["mfu"])


def native_step() -> tuple:
    rows = load(f"{DATA}/metaworld_step_native_h100host_2026-12-13.json")["rows"]
    native = [r["steps_per_s"] / 1e3 for r in rows if r["backend"] == "native" and r["threads"] == 16]
    upstream = [r["steps_per_s"] / 1e3 for r in rows if r["backend"] == "metaworld"]
    return (min(native), max(native), min(upstream), max(upstream))


def collect_image() -> tuple:
    at_once = load(f"{DATA}/metaworld_collect_at_once_h100_2026-12-13.json")["rows"][-1]
    one = [r for r in load(f"{DATA}/metaworld_collect_h100_2026-12-13.json")["rows"] if r["obs"] == "image"][-1]
    return (at_once["tasks_at_once"], at_once["steps_per_s"], one["steps_per_s"])


def speed(label: str) -> dict[int, tuple] | None:
    rows = {
        "Phase I train step, paper, batch 128, bf16, cuDNN attention, --gelu tanh": lambda: {
            2: train_step(1, "cudnn", "tanh")
        },
        "the same, XLA attention, exact GELU": lambda: {2: train_step(1, "xla", "exact")},
        "Phase II train step, paper, batch 128, bf16, XLA attention": lambda: {2: train_step(2, "xla", "exact")},
        "eval.metaworld ML45 x 10 seeds with images, untrained paper model, 2 lanes": lambda: {
            2: (
                load(f"{DATA}/eval_ml45_lanes2_h100_2026-12-13.json")["wall_s"],
                load(f"{DATA}/eval_ml45_lanes2_h100_2026-12-13.json")["reference_extrapolated_s"],
            )
        },
        "Meta-World state only, Warp route, all 45 ML45 tasks at once (65,520 envs)": lambda: {
            2: (load(f"{DATA}/metaworld_warp_mix_h100_2026-12-13.json")["rows"][-1]["steps_per_s"],)
        },
        "Meta-World state only, NativeEnv batch 256 on 16 threads": lambda: {2: native_step()},
        "Meta-World Warp physics + ray-cast 224x224 frames, frames left on the card, 4,096 envs": lambda: {
            2: tuple(
                r["steps_per_s_device"]
                for r in load(f"{DATA}/metaworld_warp_render_h200_2026-12-13.json")["rows"]
                if r["batch"] == 4096
            )
        },
        "Meta-World expert collection with OpenGL frames, 3 tasks at once": lambda: {
            0: (collect_image()[0],),
            2: collect_image()[1:],
        },
        # docs/maze.md's speed tables (`bench/maze_render.py`) keep no JSON
        "maze step + render, 224x224, batch 16,384": None,
        "maze step + render, 224x224, batch 64-16,384": None,
    }
    return rows[label]() if rows[label] else None


# -- the registry ------------------------------------------------------------------------------

MW_ML45_HEADER = (
    "method | mean SR | tasks with SR >= 0.9 | expert score | steps | train wall (2 cores) | paper (images)"
)
PROMPT_USE_HEADER = "run | prompt | STOP | MOVE_FORWARD | TURN_LEFT | TURN_RIGHT"  # counts are checked
# (file, header as `key` gives it) -> a row's expected cells {column: values}, from the row
CHECKED = {
    ("docs/results.md", MW_ML45_HEADER): lambda row: MW_ML45[plain(row[0])](),
    ("docs/results.md", "run | mean SR | tasks with SR >= 0.9 | expert score | steps | paper (images)"): lambda row: (
        mw_image(MW_IMAGE[plain(row[0])])
    ),
    (
        "docs/results.md",
        "method | steps | samples | validation SR | SR (ML45 x 10) | tasks with SR >= 0.9 | train wall (2 cores)",
    ): scaling_point,
    ("docs/results.md", "method | lr | batch | steps | samples | validation SR | chosen"): scaling_sweep,
    ("docs/results.md", "method | zero-shot | 10 episodes / task | 100 | 1,000"): lambda row: mw_few_shot(
        plain(row[0])
    ),
    (
        "docs/results.md",
        "variant | data (episodes per scene) | Phase I / II steps | SR own goal | SR decoy goal | STOP called | "
        "TF accuracy own / other / blank goal",
    ): lambda row: remedy(plain(row[0])),
    ("docs/results.md", PROMPT_USE_HEADER): prompt_use,
    (
        "docs/results.md",
        "method | run | actions | episodes | SR | SPL | SR, decoy goal | called STOP | mean steps",
    ): fusion,
    ("docs/results.md", LOCALISE_HEADER): localise,
    ("docs/results.md", "method | SR | SPL | geodesic left (m) | called STOP | mean steps | train wall"): lambda row: (
        NAV_MAIN[plain(row[0])]()
    ),
    (
        "docs/results.md",
        "ablation | run | SR per seed | SR | SPL | mean steps (seeds 0 / 1) | train wall (seeds 0 / 1)",
    ): nav_ablation,
    ("docs/results.md", "method | 0 episodes / scene (as trained) | 10 | 100 | 1,000"): lambda row: nav_few_shot(
        plain(row[0])
    ),
    ("README.md", "benchmark | hardware | result | measured"): lambda row: speed(plain(row[0])),
}
HEADER_CHECKS = {("docs/results.md", PROMPT_USE_HEADER): prompt_use_header}
DEMO = "train.demo prints these; its output is not committed"
PARAM_REPORT = "tests/dm_jax/test_param_report.py checks it against dm_jax.param_report"
UNSOURCED = {
    ("docs/results.md", "run | command | episodes | SR | SPL"): DEMO,
    ("README.md", "make demo on the 2-core CPU | wall | model SR / SPL (96 episodes) | random | expert"): DEMO,
    ("README.md", "folder | what"): "words, no numbers",
    ("README.md", "count | ours | paper (A.1)"): PARAM_REPORT,
    ("README.md", "component | parameters"): PARAM_REPORT,
}
FILES = ("docs/results.md", "README.md")


def key(table: Table) -> tuple[str, str]:
    """(file, header) without marks, and without the counts a header may carry: "STOP (17 steps)"."""
    return table.path, re.sub(r" \([\d,]+(?: steps)?\)", "", plain(table.title))


def problems(table: Table) -> list[str]:
    """What in a checked table disagrees with its JSON, or has no source named."""
    expect = CHECKED[key(table)]
    out = list(HEADER_CHECKS.get(key(table), lambda header: [])(table.header))
    for row in table.rows:
        try:
            cells = expect(row)
        except (KeyError, StopIteration, FileNotFoundError) as e:
            out.append(f"row {plain(row[0])!r} has no JSON source ({type(e).__name__}: {e})")
            continue
        for col, values in (cells or {}).items():
            bad = disagreement(row[col], values)
            if bad:
                out.append(f"row {plain(row[0])!r}, column {table.header[col]!r}: {bad}")
    return out


ALL_TABLES = [t for path in FILES for t in read_tables(path)]


def test_every_table_is_checked_or_says_why_not():
    unknown = [f"{t.path}:{t.line}: {plain(t.title)!r}" for t in ALL_TABLES if key(t) not in CHECKED | UNSOURCED]
    assert not unknown, "tables with no JSON source named in tests/test_docs_results.py:\n" + "\n".join(unknown)


@pytest.mark.parametrize("table", [t for t in ALL_TABLES if key(t) in CHECKED], ids=lambda t: f"{t.path}:{t.line}")
def test_table_agrees_with_its_json(table):
    found = problems(table)
    assert not found, f"{table.path}:{table.line} {plain(table.title)!r}:\n" + "\n".join(found)


def test_every_checked_table_is_found():
    assert set(CHECKED) <= {key(t) for t in ALL_TABLES}


def test_a_changed_number_or_an_unknown_row_is_caught():
    table = next(t for t in ALL_TABLES if key(t) == ("docs/results.md", plain(MW_ML45_HEADER)))
    row = table.rows[1]
    assert not problems(Table(table.path, table.line, table.header, (row,)))
    changed = (row[0], row[1].replace(numbers(row[1])[0], f"{float(numbers(row[1])[0]) + 0.001:.3f}"), *row[2:])
    assert len(problems(Table(table.path, table.line, table.header, (changed,)))) == 1
    unknown = ("a method the JSON does not know", *row[1:])
    assert "no JSON source" in problems(Table(table.path, table.line, table.header, (unknown,)))[0]


def test_numbers_and_rounding():
    assert numbers("**0.470 ± 0.032**") == ["0.470", "0.032"]
    assert numbers("1,500 + 1,500") == ["1500", "1500"]
    assert disagreement("0.60 ± 0.06", (0.6044, 0.0555)) is None
    assert disagreement("0.61 ± 0.06", (0.6044, 0.0555)) is not None
    assert disagreement("300 / 2000", (None, 2000)) is None
    assert disagreement("12 / 45", (12, 45, 3)) is not None
