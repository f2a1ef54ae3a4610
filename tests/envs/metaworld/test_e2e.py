"""Meta-World end to end on CPU: expert collection (state) -> Phase I -> Phase II
(state-only tiny model, MiniLM text prompts) -> eval.metaworld with the checkpoint."""

import json

import pytest

from envs.metaworld import collect
from eval import metaworld as E
from train.cli import main as train_main


@pytest.mark.slow
def test_collect_train_evaluate(tmp_path):
    data, p1, p2 = str(tmp_path / "data"), str(tmp_path / "p1"), str(tmp_path / "p2")
    collect.collect(["reach-v3", "push-v3"], data, 4, obs="state", progress_bar=False, log=lambda *a: None)
    collect.check_renderer(data, "opengl")  # as an image collection records it: the checkpoint keeps it
    common = ["--data", data, "--preset", "tiny", "--tokenization", "state_only", "--batch", "8"]
    train_main(1, ["--workdir", p1, "--steps", "20", *common])
    train_main(2, ["--workdir", p2, "--steps", "40", "--init-from", p1, *common])
    from dm_jax.checkpoint import load_params

    assert load_params(p2)[2]["frame_renderers"] == ["opengl"]
    hist = [json.loads(line) for line in open(f"{p2}/history.jsonl")]
    assert hist[-1]["loss"] < hist[0]["loss"]
    out = tmp_path / "eval.json"
    assert (
        E.main(
            [
                "--checkpoint",
                p2,
                "--tasks",
                "reach",
                "push",
                "--seeds",
                "2",
                "--reference",
                "expert",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    rows = json.loads(out.read_text())["rows"]
    model = [r for r in rows if r["policy"] == "model"]
    assert [r["task"] for r in model] == ["reach-v3", "push-v3"]
    assert all(n == 500 for r in model for n in r["per_seed"]["length"])  # the full horizon
    assert all(r["expert_return"] > 0 for r in model)
    # a state-only model cannot be asked to look at images
    assert E.main(["--checkpoint", p2, "--tasks", "reach", "--seeds", "1", "--obs", "image"]) == 2
