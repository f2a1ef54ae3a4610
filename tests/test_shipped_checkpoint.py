"""The trained ML45 state checkpoint shipped in the repository: it loads, acts on a Meta-World
task, is what `python -m eval.metaworld` evaluates when no --checkpoint is given, and is the
run the docs name: its step, its config and its episodes on 2 tasks x 2 seeds are those of
that run's committed evaluation."""

import json
import os

import numpy as np
import pytest

from dm_jax.agent import Agent
from envs.metaworld import registry
from eval import metaworld as E

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED_RUN = "il_only_b10000"  # the README names it
SHIPPED_EVAL = os.path.join(ROOT, "results", "metaworld_scaling", f"{SHIPPED_RUN}_eval.json")
# paths and run-time switches, which differ between the training's workdir and its record
NOT_COMPARED = ("name", "data", "workdir", "resume", "stop_after", "init_from")


def test_the_shipped_checkpoint_loads_and_acts_for_a_few_steps():
    agent = Agent.load(E.SHIPPED_CHECKPOINT)
    assert agent.can_act and not agent.cfg.uses_images and agent.objective.uses_prompt
    out = E.run_tasks(["reach-v3"], E.model_policy(agent), [0, 1], max_steps=5)
    r = out["reach-v3"]
    assert r["length"].tolist() == [5, 5] and np.isfinite(r["ret"]).all()
    with open(os.path.join(E.SHIPPED_CHECKPOINT, E.SHIPPED_EXPERT_RETURNS)) as f:
        returns = json.load(f)
    assert set(returns) == set(registry.resolve(["ML45"]))
    assert all(len(v) >= 100 and min(v) >= 0 and np.mean(v) > 0 for v in returns.values())


def test_eval_metaworld_evaluates_the_shipped_checkpoint_by_default(tmp_path):
    js = tmp_path / "e.json"
    assert E.main(["--seeds", "1", "--tasks", "reach", "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    assert out["checkpoint"] == E.SHIPPED_CHECKPOINT
    (row,) = out["rows"]
    assert row["policy"] == "model" and row["per_seed"]["length"] == [500]
    # the expert reference is the shipped full-horizon returns, not a fresh expert run
    with open(os.path.join(E.SHIPPED_CHECKPOINT, E.SHIPPED_EXPERT_RETURNS)) as f:
        assert row["expert_return"] == pytest.approx(E.expert_return(json.load(f)["reach-v3"]))


def test_the_shipped_checkpoint_is_the_run_the_docs_name(tmp_path):
    with open(os.path.join(ROOT, "README.md")) as f:
        assert f"run `{SHIPPED_RUN}`" in f.read()
    with open(SHIPPED_EVAL) as f:
        record = json.load(f)
    agent = Agent.load(E.SHIPPED_CHECKPOINT)
    assert agent.meta["step"] == record["budget"]["total_steps"] == record["config"]["steps"]
    trained = agent.meta["train_config"]
    for k, v in record["config"].items():
        if k not in NOT_COMPARED and k in trained:
            assert trained[k] == (v if k != "model_overrides" else dict(v)), k
    # two tasks whose first two seeds differ, so another checkpoint would show
    js = tmp_path / "e.json"
    assert E.main(["--seeds", "2", "--tasks", "dial-turn", "reach", "--json", str(js)]) == 0
    mine = {r["task"]: r["per_seed"] for r in json.loads(js.read_text())["rows"]}
    theirs = {r["task"]: r["per_seed"] for r in record["rows"] if r["task"] in mine}
    for task, seeds in mine.items():
        assert seeds["success"] == theirs[task]["success"][:2], task
        assert seeds["ret"] == pytest.approx(theirs[task]["ret"][:2], rel=1e-4), task
    assert {t: s["success"] for t, s in mine.items()} == {"dial-turn-v3": [0.0, 1.0], "reach-v3": [1.0, 0.0]}
