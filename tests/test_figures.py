"""The figures: learning curves (train.plot), SR bars (eval.metaworld --plot, eval.habitat
--plot) and attention maps (eval.attention), each written as a PNG (or GIF) of the size its
layout gives."""

import dataclasses
import json

import jax
import pytest
from PIL import Image

from dm_jax.agent import Agent
from dm_jax.config import get_config
from dm_jax.model import init_params
from dm_jax.objectives import get_objective
from dm_jax.prompts import build_prompt_encoder
from eval import attention, habitat, plots
from eval import metaworld as mw_eval
from experiments import report
from train import plot

PHASE1 = dict(loss=3.0, loss_forward=0.5, loss_inverse=5.0, inverse_acc=0.1, lr=1e-3, grad_norm=2.0)
PHASE2 = dict(loss=4.0, loss_bc=4.0, bc_acc=0.2, lr=1e-4, grad_norm=1.0)


def _write_history(workdir, record, steps):
    workdir.mkdir()
    with open(workdir / "history.jsonl", "w") as f:
        for s in range(1, steps + 1):
            f.write(json.dumps(dict({k: v / s for k, v in record.items()}, step=s, epoch=0)) + "\n")


def test_learning_curves_png(tmp_path):
    _write_history(tmp_path / "p1", PHASE1, 5)
    _write_history(tmp_path / "p2", PHASE2, 4)
    out = tmp_path / "curves.png"
    assert plot.main([str(tmp_path / "p1"), str(tmp_path / "p2"), "--out", str(out)]) == 0
    runs = {"p1": plot.read_history(str(tmp_path / "p1")), "p2": plot.read_history(str(tmp_path / "p2"))}
    assert plot.panel_keys(runs) == [
        "loss",
        "loss_bc",
        "loss_forward",
        "loss_inverse",
        "bc_acc",
        "inverse_acc",
        "lr",
        "grad_norm",
    ]
    assert Image.open(out).size == (1260, 900)  # 8 panels: 3 rows of 3, 420 x 300 pixels each
    # one workdir: the PNG goes into it by default
    assert plot.main([str(tmp_path / "p2")]) == 0
    assert Image.open(tmp_path / "p2" / "learning_curves.png").size == (1260, 600)  # 5 panels


def test_learning_curves_refuse_a_workdir_without_history(tmp_path, capsys):
    assert plot.main([str(tmp_path)]) == 2
    assert "no history.jsonl" in capsys.readouterr().err


def test_metaworld_sr_bars_beside_the_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    args = ["--checkpoint", "none", "--reference", "expert", "random", "--tasks", "reach", "push", "--seeds", "1"]
    assert mw_eval.main(args + ["--plot"]) == 2  # no --json to put the PNG beside
    assert "give --json too" in capsys.readouterr().err
    assert mw_eval.main(args + ["--json", str(out), "--plot"]) == 0
    assert Image.open(tmp_path / "eval.png").size == (640, 460)
    # the experiment report draws the same bars, one series an evaluation (its model rows)
    rows = json.loads(out.read_text())["rows"]
    series = report.sr_series({"a": {"rows": [dict(r, policy="model") for r in rows if r["policy"] == "expert"]}})
    assert series == {"a": {r["task"]: r["sr"] for r in rows if r["policy"] == "expert"}}
    plots.plot_sr_per_task(series, str(tmp_path / "report.png"), title="t", ylabel="y")
    assert Image.open(tmp_path / "report.png").size == (640, 460)


def test_habitat_sr_spl_bars_beside_the_json(tmp_path):
    out = tmp_path / "maze.json"
    habitat.main(
        ["--scenes", "Convoy", "Beach", "--difficulties", "easy", "hard", "--episodes", "2", "--seeds", "1"]
        + ["--reference", "expert", "--json", str(out), "--plot"]
    )
    # 2 difficulties a column (260 pixels each) beside the labels, SR and SPL a row each
    assert Image.open(tmp_path / "maze.png").size == (690, 600)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny image model with text and goal-image prompts, saved as a checkpoint."""
    cfg = get_config("tiny")
    cfg = cfg.replace(encoder=dataclasses.replace(cfg.encoder, depth=1))
    encoder = build_prompt_encoder("hashed-words", hashed_dim=cfg.text_prompt_dim)
    path = str(tmp_path_factory.mktemp("ckpt") / "agent")
    Agent(cfg, init_params(cfg, jax.random.PRNGKey(0)), get_objective("dualmind", 2), encoder=encoder).save(path)
    return path


@pytest.mark.filterwarnings("ignore::UserWarning")  # goal images through the model's own encoder
def test_attention_maps_of_a_maze_episode(checkpoint, tmp_path):
    png, gif = tmp_path / "att.png", tmp_path / "att.gif"
    common = ["--checkpoint", checkpoint, "--scene", "Convoy", "--max-steps", "3"]
    assert attention.main(common + ["--frames", "2", "--out", str(png)]) == 0
    # steps 0 and 2 a row each: the frame, 4 image tokens and the goal image, 130 pixels a panel
    assert Image.open(png).size == (826, 396)
    assert attention.main(common + ["--out", str(gif)]) == 0
    with Image.open(gif) as im:
        assert im.size == (826, 240) and im.n_frames == 3  # one row a step


def test_attention_maps_of_a_metaworld_episode(checkpoint, tmp_path, capsys):
    png = tmp_path / "att.png"
    common = ["--checkpoint", checkpoint, "--task", "reach-v3", "--max-steps", "2"]
    assert attention.main(common + ["--frames", "4", "--out", str(png)]) == 0
    # both steps; the prompt's panel is the heatmap over its words, with their labels
    assert Image.open(png).size == (926, 396)
    assert attention.main(common + ["--out", str(tmp_path / "att.jpg")]) == 2
    assert "--out" in capsys.readouterr().err


def test_text_token_labels_follow_the_encoder():
    encoder = build_prompt_encoder("hashed-words", hashed_dim=8)
    assert attention.text_token_labels(encoder, "Pick up the puck", 4) == ["pick", "up", "the", "puck"]
    assert attention.text_token_labels(encoder, "Pick up the puck", 5) == [f"token {i}" for i in range(5)]
    assert attention.pick_steps(10, 4) == [0, 3, 6, 9] and attention.pick_steps(2, 6) == [0, 1]
