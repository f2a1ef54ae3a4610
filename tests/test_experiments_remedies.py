"""The maze remedies as an experiment: each variant's runs and evaluations are the ones its
command lines gave (the collector's, the trainers', eval.habitat's and eval.prompt_use's
flags as the remedies were first run with), and the tiny scale runs end to end with its
report."""

import json
import os

import pytest

from eval import habitat, prompt_use
from experiments import maze_remedies
from experiments.runner import Runner
from train.cli import build_parser, train_config

W, DATA = "/w", "/w/data"


def trainer_flags(v: dict) -> list[str]:
    """The flags the remedies' trainers ran with (besides --workdir, --steps, --init-from)."""
    return [
        "--preset", "tiny", "--context", str(v["context"]), "--batch-size", "16", "--lr", "1e-3",
        "--log-every", "20", "--no-progress", "--resume",
    ]  # fmt: skip


@pytest.mark.parametrize("name", list(maze_remedies.VARIANTS))
def test_each_variant_trains_and_evaluates_as_its_command_lines(name):
    exp = maze_remedies.experiment("cpu")
    v = maze_remedies.VARIANTS[name]
    data = f"{DATA}/{maze_remedies.dataset_name(v)}"
    runs = {t.name: t for t in exp.trainings}
    expected = {}
    if v["steps1"]:
        p1 = ["--workdir", f"{W}/train/{name}_p1", "--data", data, "--steps", str(v["steps1"]), "--ckpt-every", "100"]
        expected[f"{name}_p1"] = train_config(1, build_parser(1).parse_args(p1 + trainer_flags(v)))
        p2 = ["--workdir", f"{W}/train/{name}", "--data", data, "--steps", str(v["steps2"]), "--ckpt-every", "500"]
        p2 += ["--init-from", f"{W}/train/{name}_p1"] + (["--tail-windows"] if v.get("tail_windows") else [])
    else:
        p2 = ["--workdir", f"{W}/train/{name}", "--data", data, "--steps", str(v["steps2"]), "--ckpt-every", "500"]
        p2 += ["--variant", "il_only"]
    expected[name] = train_config(2, build_parser(2).parse_args(p2 + trainer_flags(v)))
    assert sorted(n for n in runs if n in (name, f"{name}_p1")) == sorted(expected)
    for run, tcfg in expected.items():
        t = runs[run]
        init = f"{W}/train/{t.init_from}" if t.init_from else None
        assert t.train_config(f"{W}/train/{run}", (data,), init, resume=True, progress=False) == tcfg
    d = next(d for d in exp.datasets if d.name == maze_remedies.dataset_name(v))
    assert (d.scenes, d.episodes, d.noise, d.batch, d.seed) == (("eval",), v["episodes"], v["noise"], 48, 0)
    assert d.pointgoal == bool(v.get("pointgoal"))
    evals = {e.name: e for e in exp.evaluations}
    flags = "--episodes 10 --seeds 1 --first-seed 1000 --sample --decoy-goals --reference".split()
    closed = habitat.config_from_args(habitat.build_parser().parse_args(["--checkpoint", f"{W}/train/{name}", *flags]))
    assert evals[f"{name}_eval"].config(f"{W}/train/{name}", lambda n: f"{DATA}/{n}") == closed
    teacher = prompt_use.Config(f"{W}/train/{name}", (data,), batches=8)
    assert evals[f"{name}_prompt_use"].config(f"{W}/train/{name}", lambda n: f"{DATA}/{n}") == teacher


def test_variants_name_their_items():
    exp = maze_remedies.experiment("cpu")
    assert maze_remedies.variant_items(exp, ["il"]) == ("data_e60_n0.0", "il", "il_eval", "il_prompt_use")
    assert len(maze_remedies.variant_items(exp, ["base", "ctx2"])) == 9  # one dataset for both
    with pytest.raises(ValueError, match="unknown variant"):
        maze_remedies.variant_items(exp, ["bass"])


@pytest.mark.slow
def test_the_tiny_scale_runs_a_variant_end_to_end_and_reports_it(tmp_path):
    exp = maze_remedies.experiment("tiny")
    only = maze_remedies.variant_items(exp, ["base"])
    Runner(exp, str(tmp_path), only=only, log=lambda *_: None, progress=False).run("all")
    out = os.path.join(tmp_path, "results")
    base = json.load(open(os.path.join(out, "base.json")))
    assert {r["policy"] for r in base["rows"]} == {"model", "model (decoy goals)"}
    assert base["greedy"] is False
    tf = json.load(open(os.path.join(out, "base.prompt_use.json")))
    assert set(tf["rows"]) == {"own", "other", "blank"}
    summary = open(os.path.join(out, "summary.md")).read().splitlines()
    assert [line.split(" | ")[1] for line in summary[2:]] == ["own goal", "decoy goal", "blank goal"]
