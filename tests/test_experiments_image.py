"""The ML45 image experiment on its tiny scale: every stage end to end (frames collected,
Phase I and II through the Grain loader, the bfloat16 policy evaluated on frames),
a training stopped at the deadline and continued, the pack of a workdir restored on a fresh
one, the text-prompt features from a precomputed file, and the fingerprints of the state
experiment's items unchanged by the fields added for this one."""

import dataclasses
import hashlib
import json
import os

import numpy as np
import pytest

from experiments import metaworld_image, metaworld_state, transfer
from experiments.runner import Runner, StageStopped, fingerprint

ONLY = ("ml45_images", "dualmind_p1", "dualmind", "dualmind_eval")


@pytest.fixture(scope="module")
def features(tmp_path_factory):
    """The MiniLM features of the Meta-World texts in a file, as a GPU host without the weights gets them."""
    from dm_jax.prompts import build_prompt_encoder
    from dm_jax.prompts.precomputed import export_text_features
    from envs.metaworld import registry

    path = str(tmp_path_factory.mktemp("pf") / "minilm.npz")
    texts = [registry.DESCRIPTIONS[n] for n in registry.resolve(["MT50"])]
    export_text_features(build_prompt_encoder("minilm"), texts, path)
    return path


@pytest.fixture(scope="module")
def image_run(tmp_path_factory, features):
    work = str(tmp_path_factory.mktemp("mwi"))
    logs = []
    mp = pytest.MonkeyPatch()
    mp.setenv("DM_PROMPT_FEATURES", features)
    try:
        runner = Runner(metaworld_image.experiment("tiny"), work, only=ONLY, log=logs.append, progress=False)
        runner.run("all")
    finally:
        mp.undo()
    return runner, work, logs


@pytest.mark.slow
def test_all_stages_run_on_frames_in_bf16(image_run):
    runner, work, logs = image_run
    mark = json.load(open(os.path.join(work, "stages", "collect.ml45_images.json")))
    assert mark["written"] >= 1 and mark["steps"] > 0 and mark["bytes"] > 0
    ds = runner.data_dir("ml45_images")
    assert json.load(open(os.path.join(ds, "renderer.json")))["renderer"] == "opengl"
    from dm_jax.data import EpisodeDataset

    data = EpisodeDataset(ds)
    assert data.has_frames and data.frame_size == (224, 224)
    ep = data.episode(0)
    assert ep.frames.shape == (len(ep.action), 224, 224, 3) and ep.frames.dtype == np.uint8
    for name in ("phase1.dualmind_p1", "phase2.dualmind"):
        m = json.load(open(os.path.join(work, "stages", f"{name}.json")))
        assert m["config"]["num_workers"] == 0 and m["steady_samples_per_s"] > 0
    meta = json.load(open(os.path.join(work, "stages", "phase2.dualmind.json")))
    assert meta["checkpoint_step"] == 4
    ev = json.load(open(runner.eval_path("dualmind_eval")))
    assert ev["policy_dtype"] == "bfloat16"
    assert {r["task"] for r in ev["rows"] if r["policy"] == "model"} == {"reach-v3"}
    assert json.load(open(os.path.join(work, "stages", "eval.dualmind_eval.json")))["eval_seconds"] > 0
    record = json.load(open(os.path.join(work, "results", "dualmind_eval.json")))
    assert record["policy_dtype"] == "bfloat16" and record["budget"]["total_steps"] == 8


@pytest.mark.slow
def test_a_training_stopped_at_the_deadline_continues(image_run, tmp_path, features, monkeypatch):
    """A deadline already past stops Phase I at its first logged step with a checkpoint and no
    marker; the stage run again finishes it with the uninterrupted run's losses."""
    import shutil

    runner, work, _ = image_run
    monkeypatch.setenv("DM_PROMPT_FEATURES", features)
    work2 = str(tmp_path / "w")
    shutil.copytree(os.path.join(work, "data"), os.path.join(work2, "data"))
    shutil.copytree(os.path.join(work, "stages"), os.path.join(work2, "stages"))
    for f in os.listdir(os.path.join(work2, "stages")):
        if not f.startswith("collect."):
            os.unlink(os.path.join(work2, "stages", f))
    exp = runner.exp
    with pytest.raises(StageStopped, match="'dualmind_p1' stopped at the deadline at step 2 of 4"):
        Runner(exp, work2, only=ONLY, log=lambda *_: None, progress=False, deadline=0.0).run("phase1")
    assert not os.path.exists(os.path.join(work2, "stages", "phase1.dualmind_p1.json"))
    assert sorted(os.listdir(os.path.join(work2, "train", "dualmind_p1", "checkpoints"))) == ["2"]
    first = json.loads(open(os.path.join(work2, "train", "dualmind_p1", "segments.jsonl")).read())
    assert first["to_step"] == 2 and first["seconds"] > 0
    assert metaworld_image.main(["--scale", "tiny", "--workdir", work2, "--stage", "phase1", "--no-progress"]) == 0
    mark = json.load(open(os.path.join(work2, "stages", "phase1.dualmind_p1.json")))
    assert mark["segments"] == 2 and mark["seconds"] >= mark["train_seconds"] > first["seconds"]
    resumed = [json.loads(line) for line in open(os.path.join(work2, "train", "dualmind_p1", "history.jsonl"))]
    straight = [json.loads(line) for line in open(os.path.join(work, "train", "dualmind_p1", "history.jsonl"))]
    assert [m["step"] for m in resumed] == [m["step"] for m in straight] == [1, 2, 3, 4]
    assert resumed[-1]["loss"] == pytest.approx(straight[-1]["loss"], rel=1e-5)


@pytest.mark.slow
def test_the_gpu_script_runs_one_methods_runs_on_a_cpu(image_run, tmp_path, features):
    """experiments/metaworld_image_gpu.sh at the tiny scale with IL-only alone (TRAININGS,
    EVALS), on the collection already made: trained, evaluated at once, reported, the
    synthetic-batch rate benched last, the small results packed into OUT."""
    import shutil
    import subprocess
    import sys
    import tarfile

    _, work, _ = image_run
    work2, out = tmp_path / "w", tmp_path / "out"
    shutil.copytree(os.path.join(work, "data"), work2 / "data")
    (work2 / "stages").mkdir(parents=True)
    shutil.copy(os.path.join(work, "stages", "collect.ml45_images.json"), work2 / "stages")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(
        os.environ, SCALE="tiny", TRAININGS="il_only", EVALS="il_only_eval", OUT=str(out), WORKDIR=str(work2),
        PY=sys.executable, DM_PROMPT_FEATURES=features, LIMIT="900", EVAL_S="10", SYNTH_S="10",
    )  # fmt: skip
    res = subprocess.run(
        ["bash", os.path.join(root, "experiments", "metaworld_image_gpu.sh")], env=env, capture_output=True, text=True
    )
    log = (out / "run.log").read_text()
    assert res.returncode == 0, log[-3000:]
    assert sorted(os.listdir(work2 / "stages")) == [
        "collect.ml45_images.json", "eval.il_only_eval.json", "phase2.il_only.json",
    ]  # fmt: skip
    assert "il_only_eval exit 0" in log and "report exit 0" in log and "synthetic bench exit 0" in log
    assert not (work2 / "train" / "dualmind").exists()
    with tarfile.open(out / "results.tgz") as tar:
        names = tar.getnames()
    assert "stages/eval.il_only_eval.json" in names and "train_step_synthetic.json" in names
    assert any(n.startswith("results/") for n in names)


@pytest.mark.slow
def test_a_pack_restores_the_runs_on_a_fresh_workdir(image_run, tmp_path):
    """Parts of at most 1 MiB here; the collection's marker and the data are not packed, the
    finished trainings' checkpoints without their optimiser state."""
    runner, work, _ = image_run
    out = str(tmp_path / "out")
    parts = transfer.pack(work, out, part_bytes=2**20)
    assert len(parts) >= 2 and all(os.path.getsize(p) <= 2**20 for p in parts)
    names = transfer.members(work)
    assert not any(n.startswith(("data/", "stages/collect.")) for n in names)
    assert not any("/train/" in n for n in names if "/checkpoints/" in n)
    fresh = str(tmp_path / "fresh")
    restored = transfer.unpack(out, fresh)
    assert set(restored) == set(names)
    from dm_jax.checkpoint import load_params

    _, a, _ = load_params(runner.train_dir("dualmind"))
    _, b, _ = load_params(os.path.join(fresh, "train", "dualmind"))
    import jax

    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # on the fresh workdir only the collection is missing: the finished runs are skipped
    r = Runner(runner.exp, fresh, only=ONLY, log=lambda *_: None, progress=False)
    assert r.done("phase1", runner.exp.training("dualmind_p1")) and r.done("phase2", runner.exp.training("dualmind"))
    assert not os.path.exists(os.path.join(fresh, "stages", "collect.ml45_images.json"))
    # a damaged part is refused by name of the pack
    with open(parts[0], "r+b") as f:
        f.seek(100)
        f.write(b"\xff")
    with pytest.raises(transfer.TransferError, match="SHA-256 does not match"):
        transfer.unpack(out, str(tmp_path / "again"))


def test_precomputed_features_equal_the_encoders(features, monkeypatch):
    from dm_jax.prompts import PromptEncoderError, build_prompt_encoder
    from dm_jax.prompts.precomputed import PrecomputedText

    texts = ["reach the goal", "push the puck to a goal"]
    own = build_prompt_encoder("minilm")
    monkeypatch.setenv("DM_PROMPT_FEATURES", features)
    pre = build_prompt_encoder("minilm")
    assert isinstance(pre.text, PrecomputedText) and pre.identity == own.identity
    from envs.metaworld import registry

    mw = [registry.DESCRIPTIONS["reach-v3"], registry.DESCRIPTIONS["push-v3"]]
    (fa, ma), (fb, mb) = own.encode_texts(mw), pre.encode_texts(mw)
    np.testing.assert_allclose(fa, fb, atol=1e-6)
    assert (ma == mb).all()
    with pytest.raises(PromptEncoderError, match="holds no features for the text 'reach the goal'"):
        pre.encode_texts(texts)
    monkeypatch.setenv("DM_PROMPT_FEATURES", features + ".missing")
    with pytest.raises(PromptEncoderError, match="no such file"):
        build_prompt_encoder("minilm")


def test_state_experiment_fingerprints_are_unchanged():
    """The fields added later are left out at their defaults: a finished state stage's marker,
    hashed before they existed, still matches."""
    exp = metaworld_state.experiment("cpu")
    for item in exp.datasets + exp.evaluations:
        old = dataclasses.asdict(item)
        for name in type(item).LATER:
            old.pop(name)
        text = json.dumps(old, sort_keys=True, default=str)
        assert fingerprint(item) == hashlib.sha256(text.encode()).hexdigest()[:16]
    img = metaworld_image.experiment("gpu").training("dualmind_p1")
    assert fingerprint(img) != fingerprint(img.replace(num_workers=0))
    assert (
        fingerprint(img.replace(tail_windows=False)) == fingerprint(img) != fingerprint(img.replace(tail_windows=True))
    )


def test_bad_arguments_are_named(tmp_path, capsys):
    assert metaworld_image.main(["--scale", "tiny"]) == 2
    assert "--workdir is required" in capsys.readouterr().err
    assert metaworld_image.main(["--pack", str(tmp_path / "none"), "--pack-to", str(tmp_path / "o")]) == 2
    assert "no such workdir" in capsys.readouterr().err
    assert metaworld_image.main(["--workdir", str(tmp_path), "--unpack", str(tmp_path)]) == 2
    assert "no pack.json" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        metaworld_image.main(["--workdir", str(tmp_path), "--scale", "huge"])
