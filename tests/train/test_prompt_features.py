"""train.prompt_features: the Meta-World task texts' features exported to a file that
dm_jax.prompts.precomputed serves back."""

from dm_jax.prompts.precomputed import PrecomputedText
from envs.metaworld import registry
from train.prompt_features import main


def test_exports_the_task_texts_and_refuses_an_unknown_task(tmp_path, capsys):
    out = str(tmp_path / "f.npz")
    assert main(["--out", out, "--encoder", "hashed-words", "--tasks", "reach-v3", "--texts", "open it"]) == 0
    text = PrecomputedText(out)
    assert text.name == "hashed-words"
    rows = text.compute([registry.DESCRIPTIONS["reach-v3"], "open it"])
    assert len(rows) == 2 and rows[0]["tokens"].shape[1] == text.dim
    assert main(["--out", str(tmp_path / "g.npz"), "--encoder", "hashed-words", "--tasks", "no-such-v3"]) == 2
    assert "no-such-v3" in capsys.readouterr().err
