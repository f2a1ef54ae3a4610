"""The trained ML45 state checkpoint shipped in the repository: it loads, acts on a Meta-World
task, and is what `python -m eval.metaworld` evaluates when no --checkpoint is given."""

import json
import os

import numpy as np
import pytest

from dm_jax.agent import Agent
from envs.metaworld import registry
from eval import metaworld as E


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
