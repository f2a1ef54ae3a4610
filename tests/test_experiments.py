"""The experiment runner: every stage end to end on the tiny scale, a rerun that does nothing,
a killed training that continues from its checkpoint, and a changed config that is refused."""

import dataclasses
import json
import os

import pytest

from experiments import metaworld_state
from experiments.runner import Runner, StageError, fingerprint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    work = str(tmp_path_factory.mktemp("mw"))
    logs = []
    exp = metaworld_state.experiment("tiny")
    only = ("ml45", "dualmind_p1", "dualmind", "dualmind_eval", "il_only", "il_only_eval")
    runner = Runner(exp, work, only=only, log=logs.append, progress=False)
    runner.run("all")
    return runner, work, logs


@pytest.mark.slow
def test_all_stages_run_and_report(tiny_run):
    runner, work, logs = tiny_run
    for item in ("collect.ml45", "phase1.dualmind_p1", "phase2.dualmind", "phase2.il_only", "eval.dualmind_eval"):
        mark = json.load(open(os.path.join(work, "stages", f"{item}.json")))
        assert mark["seconds"] >= 0 and "cores" in mark["hardware"]
    ev = json.load(open(runner.eval_path("dualmind_eval")))
    tasks = {r["task"] for r in ev["rows"] if r["policy"] == "model"}
    assert tasks == {"reach-v3", "push-v3"}
    out = os.path.join(work, "results")
    for name in (
        "dualmind_eval.json",
        "dualmind_eval.md",
        "il_only_eval.json",
        "summary.md",
        "sr_per_task.png",
        "learning_curves.png",
    ):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    record = json.load(open(os.path.join(out, "dualmind_eval.json")))
    # DualMind's budget counts its Phase I too: both phases' steps, as the baselines' single run
    assert record["budget"]["total_steps"] == 8
    il = json.load(open(os.path.join(out, "il_only_eval.json")))
    assert il["budget"]["total_steps"] == 8
    summary = open(os.path.join(out, "summary.md")).read()
    assert "dualmind_eval" in summary and "il_only_eval" in summary and "reach-v3" in summary
    assert any("stage eval" in line and "cores" in line for line in logs)


@pytest.mark.slow
def test_rerunning_finished_stages_does_nothing(tiny_run):
    runner, work, _ = tiny_run
    before = {f: os.path.getmtime(os.path.join(work, "stages", f)) for f in os.listdir(os.path.join(work, "stages"))}
    ckpts = sorted(os.listdir(os.path.join(work, "train", "dualmind", "checkpoints")))
    logs = []
    Runner(runner.exp, work, only=tuple(runner.only), log=logs.append, progress=False).run("all")
    after = {f: os.path.getmtime(os.path.join(work, "stages", f)) for f in os.listdir(os.path.join(work, "stages"))}
    assert before == after
    assert sorted(os.listdir(os.path.join(work, "train", "dualmind", "checkpoints"))) == ckpts
    assert sum("already finished, skipped" in line for line in logs) == 6


@pytest.mark.slow
def test_a_changed_config_is_refused_naming_the_item(tiny_run):
    runner, work, _ = tiny_run
    exp = runner.exp
    changed = exp.training("dualmind").replace(lr=0.5)
    exp2 = dataclasses.replace(exp, trainings=tuple(changed if t.name == "dualmind" else t for t in exp.trainings))
    assert fingerprint(changed) != fingerprint(exp.training("dualmind"))
    with pytest.raises(StageError, match="phase2 'dualmind'.*another config"):
        Runner(exp2, work, only=("dualmind",), log=lambda *_: None, progress=False).run("phase2")


@pytest.mark.slow
def test_a_killed_training_continues_from_its_checkpoint(tiny_run, tmp_path, monkeypatch):
    """A run stopped after 2 of its 4 steps (a kill between checkpoints) and run again ends with
    the same losses as the uninterrupted run of the fixture."""
    runner, work, _ = tiny_run
    import shutil

    from train import loop

    work2 = str(tmp_path / "mw")
    shutil.copytree(os.path.join(work, "data"), os.path.join(work2, "data"))
    exp = dataclasses.replace(
        runner.exp,
        trainings=tuple(t.replace(ckpt_every=2) if t.name == "il_only" else t for t in runner.exp.trainings),
    )
    real_run = loop.run

    def killed(tcfg, **kw):
        real_run(dataclasses.replace(tcfg, stop_after=2), **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "run", killed)
    r2 = Runner(exp, work2, only=("ml45", "il_only"), log=lambda *_: None, progress=False)
    r2.run("collect")
    with pytest.raises(KeyboardInterrupt):
        r2.run("phase2")
    assert not os.path.exists(os.path.join(work2, "stages", "phase2.il_only.json"))
    monkeypatch.setattr(loop, "run", real_run)
    r2.run("phase2")
    resumed = [json.loads(line) for line in open(os.path.join(work2, "train", "il_only", "history.jsonl"))]
    straight = [json.loads(line) for line in open(os.path.join(work, "train", "il_only", "history.jsonl"))]
    last = {m["step"]: m["loss"] for m in resumed}
    assert last[4] == pytest.approx({m["step"]: m["loss"] for m in straight}[4], rel=1e-6)


def test_unknown_items_and_stages_are_named(tmp_path):
    exp = metaworld_state.experiment("tiny")
    with pytest.raises(StageError, match="unknown item.*'nope'"):
        Runner(exp, str(tmp_path), only=("nope",))
    with pytest.raises(StageError, match="unknown stage 'train'"):
        Runner(exp, str(tmp_path)).run("train")
    with pytest.raises(StageError, match="unknown scale 'huge'"):
        metaworld_state.experiment("huge")
    assert metaworld_state.main(["--workdir", str(tmp_path), "--only", "nope"]) == 2


@pytest.mark.slow
def test_a_shipped_checkpoint_is_what_eval_metaworld_evaluates(tiny_run, tmp_path):
    runner, work, _ = tiny_run
    from eval import metaworld as E

    out = str(tmp_path / "shipped")
    metaworld_state.ship(runner, "dualmind", out)
    with open(os.path.join(out, "expert_returns.json")) as f:
        returns = json.load(f)
    assert set(returns) == {"reach-v3", "push-v3"} and all(len(v) == 1 for v in returns.values())
    js = tmp_path / "e.json"
    assert (
        E.main(
            [
                "--checkpoint",
                out,
                "--tasks",
                "reach",
                "--seeds",
                "1",
                "--expert-data",
                os.path.join(out, "expert_returns.json"),
                "--json",
                str(js),
            ]
        )
        == 0
    )
    rows = json.loads(js.read_text())["rows"]
    assert rows[0]["expert_return"] == pytest.approx(returns["reach-v3"][0])
    with pytest.raises(StageError, match="exists"):
        metaworld_state.ship(runner, "dualmind", out)
    with pytest.raises(StageError, match="has not finished"):
        metaworld_state.ship(runner, "jointly", str(tmp_path / "x"))
    # replaced whole by another run, the expert returns read from the old checkpoint's own file first
    from dm_jax.agent import Agent

    metaworld_state.ship(runner, "il_only", out, expert_returns=os.path.join(out, "expert_returns.json"), replace=True)
    assert Agent.load(out).meta["train_config"]["variant"] == "il_only"
    assert json.load(open(os.path.join(out, "expert_returns.json"))) == returns
    assert sorted(os.listdir(tmp_path)) == sorted(p for p in os.listdir(tmp_path) if not p.endswith((".tmp", ".old")))


@pytest.mark.slow
def test_few_shot_runs_fine_tune_the_ml45_runs_and_report_their_own_table(tiny_run):
    """The held-out stage at the smallest size: DualMind and IL-only start from their ML45 runs'
    every weight, Scratch from random weights, each evaluated on the held-out task only, and the
    report gives them a section and a figure of their own."""
    from dm_jax import checkpoint as ckpt_lib

    runner, work, _ = tiny_run
    ood = ("ood1_dualmind", "ood1_il_only", "ood1_scratch")
    zero_shot = ("ood0_dualmind_eval", "ood0_il_only_eval")
    only = ("ood1", "ood2", "dualmind_blocks", *ood, *(f"{n}_eval" for n in ood), *zero_shot)
    Runner(runner.exp, work, only=only, log=lambda *_: None, progress=False).run("all")
    for name, source in zip(ood, ("dualmind_blocks", "il_only", None)):
        _, _, meta = ckpt_lib.load_params(runner.train_dir(name))
        init = meta["train_config"]["init_from"]
        assert (init is None) if source is None else init == runner.train_dir(source)
        ev = json.load(open(runner.eval_path(f"{name}_eval")))
        assert {r["task"] for r in ev["rows"] if r["policy"] == "model"} == {"door-lock-v3"}
    # DualMind's fine-tune trains what its ML45 run trained: the causal blocks too
    assert runner.exp.training("ood1_dualmind").train_blocks == runner.exp.training("dualmind_blocks").train_blocks
    out = os.path.join(work, "results")
    summary = open(os.path.join(out, "summary.md")).read()
    few_shot = summary.split("## Few-shot on held-out tasks (door-lock-v3)")[1]
    for method in ("dualmind", "il_only", "scratch"):
        assert f"| {method} |" in few_shot
    assert "| 0 episodes / task | 1 episodes / task |" in few_shot  # zero-shot, then fine-tuned
    zs = json.load(open(runner.eval_path("ood0_il_only_eval")))
    assert zs["checkpoint"] == runner.train_dir("il_only")
    assert os.path.getsize(os.path.join(out, "few_shot_ood2.png")) > 0


def test_few_shot_cells_give_mean_and_std_over_training_seeds():
    from experiments import report

    assert report._mean_std([0.5]) == "0.500"
    assert report._mean_std([0.2, 0.4]) == "0.300 ± 0.100 (n=2)"
    exp = metaworld_state.experiment("tiny")

    def ev(training, sr):
        return {"training": training, "rows": [{"policy": "model", "task": "door-lock-v3", "sr": sr}]}

    evals = {"ood1_il_only_eval": ev("ood1_il_only", 0.2), "ood0_il_only_eval": ev("il_only", 0.1)}
    assert report.few_shot_runs(exp, evals) == {"il_only": {1: [0.2], 0: [0.1]}}
    # a second training seed of the same cell joins it
    exp2 = metaworld_state.experiment("tiny")
    import dataclasses as dc

    seed1 = exp2.training("ood1_il_only").replace(name="ood1_il_only_s1", seed=1)
    exp2 = dc.replace(
        exp2,
        trainings=(*exp2.trainings, seed1),
        evaluations=(*exp2.evaluations, dc.replace(exp2.evaluations[-1], name="s1_eval", training=seed1.name)),
    )
    evals["s1_eval"] = ev("ood1_il_only_s1", 0.4)
    assert report.few_shot_cells(exp2, evals)["il_only"][1] == pytest.approx(0.3)


def test_seeded_ml45_runs_are_the_same_config_under_another_seed_and_report_mean_std():
    """The SEEDED runs exist under every other training seed, each starting from its own
    seed's Phase I, and the report gives mean ± std over the seeds of each run."""
    from experiments import report

    exp = metaworld_state.experiment("tiny")
    s1 = exp.training("dualmind_blocks_s1")
    assert s1.seed == 1 and s1.init_from == "dualmind_p1_s1"
    assert s1.replace(name="dualmind_blocks", seed=0, init_from="dualmind_p1") == exp.training("dualmind_blocks")
    assert exp.training("dualmind_p1_s1").seed == 1 and exp.training("il_only_s1").seed == 1
    names = [t.name for t in exp.trainings]
    assert names.index("dualmind_p1_s1") < names.index("dualmind_blocks_s1")
    assert "jointly_s1" not in names and "il_only_s2" not in names  # the tiny scale trains seeds 0 and 1

    def ev(training, srs):
        return {
            "training": training,
            "rows": [{"policy": "model", "task": f"t{i}", "sr": v} for i, v in enumerate(srs)],
        }

    evals = {
        "il_only_eval": ev("il_only", [1.0, 0.0]),
        "il_only_s1_eval": ev("il_only_s1", [1.0, 1.0]),
        "jointly_eval": ev("jointly", [0.5, 0.5]),
    }
    assert report.seed_runs(exp, evals) == {"il_only": [(0.5, 1), (1.0, 2)], "jointly": [(0.5, 0)]}
    table = "\n".join(report._seeds_table(exp, evals))
    assert "| il_only | 2 | 0.750 ± 0.250 | 1.5 ± 0.5 | 0.500, 1.000 |" in table
    assert "jointly" not in table  # one seed: no row


# the Training fields a report recorded before a Training carried TrainConfig overrides, and
# the defaults at which those added later were left out of its fingerprint
RECORDED_LATER = dict(bf16=False, num_workers=0, loader="host")


@pytest.mark.parametrize(
    "folder, module",
    [("metaworld_state", "metaworld_state"), ("maze_nav", "maze_nav"), ("metaworld_scaling", "metaworld_scaling")],
)
def test_finished_trainings_keep_their_fingerprints(folder, module):
    """Every training of the committed results, as the report recorded its config then: the
    fingerprint its markers hold is the one the experiment's Training has now, so finished
    stages stay finished. A report that recorded every TrainConfig field (`describe`, as
    reports do now) must equal the Training's description now."""
    import glob
    import hashlib
    import importlib

    from experiments.runner import describe

    exp = importlib.import_module(f"experiments.{module}").experiment("cpu")
    seen = whole = 0
    paths = [
        p
        for pattern in ("*_eval.json", "*_val.json")
        for p in glob.glob(os.path.join(ROOT, "results", folder, pattern))
    ]
    for path in sorted(paths):
        with open(path) as f:
            record = json.load(f)
        if "training" not in record:  # an evaluator's own output (a CLI run), not a report's record
            continue
        old = record["config"]
        now = json.loads(json.dumps(describe(exp.training(old["name"])), default=str))
        if set(old) == set(now):
            assert old == now, old["name"]
            whole += 1
        else:
            old = {k: v for k, v in old.items() if RECORDED_LATER.get(k, object()) != v}
            marked = hashlib.sha256(json.dumps(old, sort_keys=True, default=str).encode()).hexdigest()[:16]
            assert fingerprint(exp.training(old["name"])) == marked, old["name"]
        seen += 1
    assert seen >= 8 and (whole > 0 or folder == "metaworld_state")
