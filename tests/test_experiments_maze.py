"""The maze experiment end to end on its tiny scale: collection, DualMind's two phases, the
evaluations by eval.habitat, a few-shot fine-tune and the report; a rerun that does
nothing; the experiment's definition (shared budget, seeds, ablations)."""

import dataclasses
import json
import os

import numpy as np
import pytest

from dm_jax.checkpoint import read_meta
from experiments import maze_nav, maze_report
from experiments.runner import Runner

ONLY = (
    "maze",
    "dualmind_p1",
    "dualmind",
    "dualmind_eval",
    "ood1",
    "ood1_dualmind",
    "ood1_dualmind_eval",
    "ood0_dualmind_eval",
    "maze_pointgoal",
    "dualmind_pointgoal_p1",
    "dualmind_pointgoal",
    "dualmind_pointgoal_eval",
    "dualmind_privileged_p1",
    "dualmind_privileged",
    "dualmind_privileged_eval",
    "dualmind_early",
    "dualmind_early_eval",
    "dualmind_early_greedy_eval",
)


@pytest.fixture(scope="module")
def tiny_maze(tmp_path_factory):
    work = str(tmp_path_factory.mktemp("maze"))
    runner = Runner(maze_nav.experiment("tiny"), work, only=ONLY, log=lambda *_: None, progress=False)
    runner.run("all")
    return runner, work


@pytest.mark.slow
def test_every_stage_runs_and_the_report_has_the_main_few_shot_and_ablation_tables(tiny_maze):
    runner, work = tiny_maze
    for item in ("collect.maze", "collect.ood1", "phase1.dualmind_p1", "phase2.dualmind", "eval.dualmind_eval"):
        mark = json.load(open(os.path.join(work, "stages", f"{item}.json")))
        assert "cores" in mark["hardware"]
    assert json.load(open(os.path.join(work, "stages", "collect.maze.json")))["episodes"] == 2
    ev = json.load(open(runner.eval_path("dualmind_eval")))
    policies = {r["policy"] for r in ev["rows"]}
    assert policies == {"model", "expert", "random"}  # the main DualMind evaluation carries the references
    assert {r["scene"] for r in ev["rows"]} == {"Convoy", "overall"}
    assert {r["policy"] for r in json.load(open(runner.eval_path("ood1_dualmind_eval")))["rows"]} == {"model"}
    ood = json.load(open(runner.eval_path("ood1_dualmind_eval")))
    assert {r["scene"] for r in ood["rows"]} == {"Goffs", "overall"}  # the held-out scene
    out = os.path.join(work, "results")
    for name in ("summary.md", "dualmind_eval.json", "main_sr_spl.png", "few_shot.png", "learning_curves.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    summary = open(os.path.join(out, "summary.md")).read()
    assert "## Main result" in summary and "| expert (reference) |" in summary
    assert "| SMART-only | smart_only | 0 | not run |" in summary  # asked for, not run here
    assert "## Context length (paper Fig. 12)" in summary
    few = summary.split("## Few-shot on held-out scenes")[1]
    assert "| 0 episodes / scene | 1 episodes / scene |" in few and "| dualmind |" in few
    record = json.load(open(os.path.join(out, "dualmind_eval.json")))
    assert record["budget"]["total_steps"] == 4  # Phase I + Phase II: what IL-only spends in its single run
    assert "| IL-only | il_only | 0 | not run |" in summary
    # the pointgoal control: its data carries the goal vector, its evaluation ran with the sensor
    assert json.load(open(runner.eval_path("dualmind_pointgoal_eval")))["state_sensors"] == ["pointgoal"]
    assert ev["state_sensors"] == []
    assert "## Goal legibility" in summary and "| dualmind_pointgoal | 1 |" in summary
    # the privileged remedy: the same data, the vector hidden from the policy and a Phase II target
    meta, _, _ = read_meta(runner.train_dir("dualmind_privileged"))
    assert meta["model_config"]["privileged_state"] == 3
    history_path = os.path.join(runner.train_dir("dualmind_privileged"), "history.jsonl")
    history = [json.loads(line) for line in open(history_path)]
    bc_steps = [h for h in history if "loss_bc" in h]
    assert bc_steps and all(np.isfinite(h["loss_privileged"]) for h in bc_steps)
    assert json.load(open(runner.eval_path("dualmind_privileged_eval")))["state_sensors"] == ["pointgoal"]
    assert "| dualmind_privileged | 1 |" in summary
    # goal fusion: Phase II from the same Phase I run, the option recorded, sampled and greedy
    # evaluations with decoy goals, and the report's table of both
    meta, _, _ = read_meta(runner.train_dir("dualmind_early"))
    assert meta["model_config"]["goal_fusion"] == "early" and meta["feature_caches"] is None
    for name, greedy in (("dualmind_early_eval", False), ("dualmind_early_greedy_eval", True)):
        fused = json.load(open(runner.eval_path(name)))
        assert {r["policy"] for r in fused["rows"]} == {"model", "model (decoy goals)"} and fused["greedy"] == greedy
    fusion = summary.split("## Goal fusion: where the goal image enters")[1]
    assert "| DualMind, early fusion | dualmind_early | greedy |" in fusion
    assert "| DualMind, FiLM | dualmind_film | sampled | not run |" in fusion
    assert "| DualMind, early fusion | dualmind_early | 1 |" in summary  # the seeds table counts one seed


@pytest.mark.slow
def test_rerunning_finished_stages_does_nothing(tiny_maze):
    runner, work = tiny_maze
    stages = os.path.join(work, "stages")
    before = {f: os.path.getmtime(os.path.join(stages, f)) for f in os.listdir(stages)}
    logs = []
    Runner(runner.exp, work, only=ONLY, log=logs.append, progress=False).run("all")
    assert before == {f: os.path.getmtime(os.path.join(stages, f)) for f in os.listdir(stages)}
    assert sum("already finished, skipped" in line for line in logs) == len(before)


def test_the_experiment_shares_one_budget_and_defines_the_seeds_and_ablations():
    exp = maze_nav.experiment("cpu")
    runs = {t.name: t for t in exp.trainings}
    p1, p2 = runs["dualmind_p1"].steps, runs["dualmind"].steps
    for name in ("il_only", "smart_only", "jointly", "gato_ct", "il_only_s1", "gato_ct_s1"):
        assert runs[name].steps == p1 + p2 and runs[name].phase == 2, name
    for name, t in runs.items():
        if not name.startswith("ood"):
            data = ("maze_pointgoal",) if "pointgoal" in name or "privileged" in name else ("maze",)
            assert (t.batch_size, t.lr, t.data) == (16, 1e-3, data), name
    datasets = {d.name: d for d in exp.datasets}
    assert datasets["maze_pointgoal"] == dataclasses.replace(datasets["maze"], name="maze_pointgoal", pointgoal=True)
    assert runs["dualmind_pointgoal_s1"].init_from == "dualmind_pointgoal_p1_s1"
    for name in ("dualmind_privileged_p1", "dualmind_privileged", "dualmind_privileged_s1"):
        assert dict(runs[name].model_overrides) == {"privileged_state": 3} and runs[name].data == ("maze_pointgoal",)
    assert runs["dualmind"].train_blocks and runs["dualmind"].init_from == "dualmind_p1"
    assert runs["dualmind_s1"].init_from == "dualmind_p1_s1" and runs["dualmind_p1_s1"].seed == 1
    assert dict(runs["dualmind_single_p1"].model_overrides) == {"tokenization": "single"}
    assert dict(runs["dualmind_ctx10"].model_overrides) == {"context": 10}
    assert dict(runs["dualmind_ctx10_p1"].model_overrides) == {"context": 10}  # both phases
    assert runs["gato_ct"].variant == "gato_ct"
    # goal fusion: DualMind's Phase II from the paper's Phase I run, and IL-only, the option set
    for name, fusion in (("dualmind_early", "early"), ("dualmind_film", "film"), ("il_only_early", "early")):
        assert dict(runs[name].model_overrides) == {"goal_fusion": fusion}, name
    assert runs["dualmind_early"].init_from == "dualmind_p1" and runs["dualmind_film"].steps == p2
    assert runs["il_only_early"].steps == p1 + p2 and runs["il_only_early"].variant == "il_only"
    # few-shot: fine-tunes start from the training-scene runs; Scratch from nothing
    assert runs["ood100_dualmind"].init_from == "dualmind" and runs["ood100_dualmind"].train_blocks
    assert runs["ood100_il_only"].init_from == "il_only" and runs["ood100_scratch"].init_from is None
    evals = {e.name: e for e in exp.evaluations}
    assert evals["dualmind_eval"].episodes == 100 and evals["dualmind_eval"].scenes == ("eval",)
    assert evals["ood10_scratch_eval"].scenes == ("heldout",)
    assert evals["ood10_scratch_eval"].episodes == 50  # 750 held-out episodes a run
    for name in ("dualmind_decoy_eval", "dualmind_greedy_eval", "dualmind_early_eval", "dualmind_early_greedy_eval"):
        assert evals[name].decoy_goals and evals[name].sample == ("greedy" not in name), name
    assert not evals["dualmind_eval"].decoy_goals  # the recorded evaluation keeps its config
    tables = maze_nav.tables(exp)
    contexts = [run for _, run in tables["Context length (paper Fig. 12)"]]
    assert contexts == ["dualmind_ctx2", "dualmind_ctx4", "dualmind", "dualmind_ctx10"]
    # the ablations again on the pointgoal control: the same overrides, that data, both seeds
    for seed in ("", "_s1"):
        assert runs["gato_ct_pointgoal" + seed].variant == "gato_ct"
        assert runs["gato_ct_pointgoal" + seed].steps == p1 + p2
        assert dict(runs["dualmind_pointgoal_single" + seed].model_overrides) == {"tokenization": "single"}
        assert runs["dualmind_pointgoal_ctx2" + seed].init_from == "dualmind_pointgoal_ctx2_p1" + seed
        assert dict(runs["dualmind_pointgoal_ctx2_p1" + seed].model_overrides) == {"context": 2}
    control = [run for _, run in tables["On the pointgoal control: context length"]]
    assert control == [f"dualmind_pointgoal{c}" for c in ("_ctx2", "_ctx4", "", "_ctx10")]
    assert [run for _, run in tables["On the pointgoal control: TokenLearner against one state token"]] == [
        "dualmind_pointgoal",
        "dualmind_pointgoal_single",
    ]
    assert "On the pointgoal control: context length" not in maze_nav.tables(maze_nav.experiment("tiny"))


def test_the_report_averages_training_seeds_and_names_runs_not_yet_run():
    exp = maze_nav.experiment("tiny")

    def ev(training, sr):
        row = dict(policy="model", scene="overall", difficulty="overall", success=sr, spl=sr / 2)
        return {"training": training, "rows": [dict(row, distance_to_goal=1.0, stopped=1.0, steps=10.0)]}

    evals = {"dualmind_eval": ev("dualmind", 0.2), "dualmind_s1_eval": ev("dualmind_s1", 0.4)}
    # another evaluation of a run (greedy, with decoys) is not a training seed of it
    runs = maze_report.by_run(exp, dict(evals, dualmind_greedy_eval=ev("dualmind", 0.9)))
    assert [r["success"] for r in runs["dualmind"]] == [0.2, 0.4]
    b = dict(total_steps=4, total_seconds=60.0, chain=[dict(hardware="cpu")])
    table = "\n".join(maze_report._table(maze_nav.MAIN, runs, {"dualmind": b}))
    assert "| DualMind | dualmind | 2 | 0.300 ± 0.100 | 0.150 ± 0.050 |" in table
    assert "| IL-only | il_only | 0 | not run |" in table


def test_the_report_of_a_later_seed_alone_names_that_seed():
    """`--only` a seed-1 evaluation: its run's row still gets a budget, marked as seed 1's."""
    exp = maze_nav.experiment("tiny")
    row = dict(policy="model", scene="overall", difficulty="overall", success=0.5, spl=0.25)
    ev = {"training": "dualmind_s1", "rows": [dict(row, distance_to_goal=1.0, stopped=1.0, steps=10.0)]}
    b = dict(total_steps=4, total_seconds=120.0, chain=[dict(hardware="cpu")])
    summary = maze_report.summary_markdown(exp, {"dualmind_s1_eval": ev}, {"dualmind_s1_eval": b})
    assert "| DualMind | dualmind | 1 | 0.500 | 0.250 |" in summary and "| 2.0 min (seed 1) | cpu |" in summary


def test_an_unknown_scale_or_item_is_named():
    assert maze_nav.main(["--workdir", "/tmp/unused", "--only", "nope"]) == 2
    with pytest.raises(SystemExit):
        maze_nav.main(["--workdir", "/tmp/unused", "--scale", "huge"])
