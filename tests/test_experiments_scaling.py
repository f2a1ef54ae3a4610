"""The compute-scaling experiment: every method spends the same samples at every budget, with
metaworld_state's recipe (its 3,000-step runs are the largest budget), each run scored on the
validation variations and the evaluation seeds; the tiny scale runs end to end and reports
SR against samples."""

import json
import os

import pytest

from experiments import metaworld_scaling as S
from experiments import metaworld_state
from experiments.runner import Runner


def test_every_method_spends_each_budget_in_full():
    exp = S.experiment("cpu")
    runs = {t.name: t for t in exp.trainings}
    for b in S.SCALES["cpu"]["budgets"]:
        (il,), (p1, dm) = S.runs_of("il_only", f"b{b}"), S.runs_of("dualmind", f"b{b}")
        assert runs[il].steps == b and runs[p1].steps + runs[dm].steps == b
        assert runs[dm].init_from == p1 and runs[dm].train_blocks
        assert {runs[n].batch_size for n in (il, p1, dm)} == {256}
        assert {dict(runs[n].config)["warmup_steps"] for n in (il, p1, dm)} == {b // 30}
    evals = {e.name: e for e in exp.evaluations}
    assert evals["il_only_b300_val"].variations == "validation" and evals["il_only_b300_eval"].variations == "eval"
    assert evals["dualmind_b300_eval"].seeds == 10 and evals["dualmind_b300_eval"].training == "dualmind_b300"
    config = evals["dualmind_b300_val"].config("/w/train/dualmind_b300", lambda n: f"/w/data/{n}")
    assert config.variations == "validation" and config.expert_data == S.SHIPPED_EXPERT_RETURNS
    assert os.path.exists(S.SHIPPED_EXPERT_RETURNS)


def test_the_3000_step_budget_is_metaworld_states_recipe():
    """At 3,000 steps the study's runs are metaworld_state's il_only, dualmind_p1 and
    dualmind_blocks but for how often they checkpoint and log: those runs' evaluations are the
    report's reference point beside this study's."""
    mine = {t.name: dict(t.config) for t in S.experiment("cpu").trainings}
    theirs = {t.name: dict(t.config) for t in metaworld_state.experiment("cpu").trainings}
    pairs = {"il_only_b3000": "il_only", "dualmind_p1_b3000": "dualmind_p1", "dualmind_b3000": "dualmind_blocks"}
    for a, b in pairs.items():
        drop = ("ckpt_every", "log_every")
        assert {k: v for k, v in mine[a].items() if k not in drop} == {
            k: v for k, v in theirs[b].items() if k not in drop
        }, a


def test_the_sweep_spends_one_budget_of_samples_on_each_setting():
    s = S.SCALES["cpu"]
    points = S.sweep_points(s)
    assert {steps * batch for _, _, batch, steps in points} == {w["samples"] for w in s["sweeps"]}
    assert ("b300", 1e-3, 256, 300) in points  # the 300-step budget's run is the first sweep's base setting
    assert ("b1000", 1e-3, 256, 1000) in points and ("sweep_lr0.003_bs256_s256000", 3e-3, 256, 1000) in points
    runs = {t.name: t for t in S.experiment("cpu").trainings}
    t = runs["il_only_sweep_lr0.001_bs128"]
    assert (t.steps, t.batch_size, dict(t.config)["warmup_steps"]) == (600, 128, 20)
    names = {e.name for e in S.experiment("cpu").evaluations}
    assert "dualmind_sweep_lr0.003_bs256_val" in names and "dualmind_sweep_lr0.003_bs256_eval" not in names


def test_an_evaluation_of_a_kept_step_names_its_folder():
    e = S.experiment("cpu").evaluations[0]
    stepped = e.__class__(**{**e.__dict__, "step": 200})
    assert stepped.config("/w/train/x", str).checkpoint == "/w/train/x/checkpoints/200"


@pytest.mark.slow
def test_the_tiny_scale_reports_sr_against_samples(tmp_path):
    runner = Runner(S.experiment("tiny"), str(tmp_path), log=lambda *_: None, progress=False)
    runner.run("all")
    out = tmp_path / "results"
    scaling = json.load(open(out / "scaling.json"))["methods"]
    assert set(scaling) == {"il_only", "dualmind"}
    for method, points in scaling.items():
        assert [p["steps"] for p in points] == [4, 8]
        assert [p["samples"] for p in points] == [32, 64]
        for p in points:
            assert 0.0 <= p["val_sr"] <= 1.0 and 0.0 <= p["eval_sr"] <= 1.0, method
    val = json.load(open(out / "il_only_b4_val.json"))
    assert val["variations"] == "validation" and val["seeds"] == 1
    assert json.load(open(out / "il_only_b4_eval.json"))["variations"] == "eval"
    table = open(out / "scaling.md").read()
    assert "| dualmind | 8 | 64 |" in table
    # the sweeps: both settings at 32 samples (one is the 4-step budget's own run), then both at
    # 64 (the 8-step budget's and one more), one chosen at each by validation SR
    found = json.load(open(out / "scaling.json"))["sweep"]
    for method in ("il_only", "dualmind"):
        rows = found[method]["settings"]
        assert [(r["lr"], r["batch"], r["steps"]) for r in rows] == [
            (1e-3, 8, 4),
            (3e-3, 8, 4),
            (1e-3, 8, 8),
            (3e-3, 8, 8),
        ]
        for samples in (32, 64):
            best = max((r for r in rows if r["samples"] == samples), key=lambda r: r["val_sr"])
            assert found[method]["chosen"][str(samples)] == dict(lr=best["lr"], batch=best["batch"])
    assert "| il_only | 0.003 | 8 | 4 | 32 |" in table and "| dualmind | 0.003 | 8 | 8 | 64 |" in table
    assert os.path.getsize(out / "scaling.png") > 0
