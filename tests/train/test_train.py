"""Training: a tiny Phase I + Phase II run, exact resume, freezing, data parallelism,
non-finite stops and checkpoint/config errors."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from dm_jax import checkpoint as ckpt_lib
from dm_jax.config import get_config
from dm_jax.data import write_synthetic_dataset
from train.loop import NonFiniteLoss, TrainConfig, run

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Smaller than `tiny` where a test only needs the machinery: compiles in seconds.
MICRO = {"layers": 1, "encoder": {"depth": 1}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "synthetic"
    write_synthetic_dataset(root, 24, seed=0, frame_size=64, max_len=12)
    return str(root)


def tcfg(workdir, data, **kw):
    base = dict(
        workdir=str(workdir),
        data=(data,),
        batch_size=4,
        steps=6,
        ckpt_every=3,
        log_every=1,
        progress=False,
        model_overrides=MICRO,
        lr=1e-3,
    )
    base.update(kw)
    return TrainConfig(**base)


def losses(summary):
    return [h["loss"] for h in summary["history"]]


def test_resume_is_exact(tmp_path, dataset):
    full = run(tcfg(tmp_path / "full", dataset))
    part = run(tcfg(tmp_path / "killed", dataset, stop_after=4))  # "killed" after step 4 (ckpt at 3)
    assert part["last_checkpoint"] == 3
    rest = run(tcfg(tmp_path / "killed", dataset, resume=True))
    assert [h["step"] for h in rest["history"]] == [4, 5, 6]
    np.testing.assert_allclose(losses(rest), losses(full)[3:], rtol=1e-5, atol=1e-6)
    # history.jsonl is an unbroken run's: the killed run's step 4 (past its checkpoint) is cut on resume.
    lines = [json.loads(l) for l in open(tmp_path / "killed" / "history.jsonl")]
    assert [l["step"] for l in lines] == [1, 2, 3, 4, 5, 6]


def test_phase2_freezes_all_but_xattn_prompt_and_bc(tmp_path, dataset):
    p1 = run(tcfg(tmp_path / "p1", dataset, steps=3))
    _, params1, _ = ckpt_lib.load_params(str(tmp_path / "p1"))
    run(tcfg(tmp_path / "p2", dataset, phase=2, steps=3, init_from=str(tmp_path / "p1"), train_blocks=False))
    _, params2, meta = ckpt_lib.load_params(str(tmp_path / "p2"))
    assert meta["objective"]["trainable"] == "phase2"
    for key in (
        "image_encoder",
        "image_tokenizer",
        "state_proj",
        "action_embed",
        "timestep_embed",
        "inverse_head",
        "forward_head",
        "hindsight_head",
        "mask_embed",
    ):
        for a, b in zip(jax.tree_util.tree_leaves(params1[key]), jax.tree_util.tree_leaves(params2[key])):
            np.testing.assert_array_equal(a, b, err_msg=key)
    for a, b in zip(
        jax.tree_util.tree_leaves(params1["trunk"]["block_0"]), jax.tree_util.tree_leaves(params2["trunk"]["block_0"])
    ):
        np.testing.assert_array_equal(a, b)
    # The trainable parts moved (so the test above can fail if freezing broke the other way).
    assert not np.allclose(params1["bc_head"]["kernel"], params2["bc_head"]["kernel"])
    moved = jax.tree_util.tree_leaves(params2["trunk"]["xattn_0"])
    assert any(np.abs(np.asarray(x)).sum() > 0 for x in moved)
    assert p1["param_counts"]["trainable"] > 0


def test_phase2_trains_the_causal_blocks_by_default(tmp_path, dataset):
    """DualMind's default Phase II set: the causal blocks train with the cross-attention and BC
    head, the observation encoders stay frozen."""
    run(tcfg(tmp_path / "p1", dataset, steps=3))
    _, params1, _ = ckpt_lib.load_params(str(tmp_path / "p1"))
    run(tcfg(tmp_path / "p2", dataset, phase=2, steps=3, init_from=str(tmp_path / "p1")))
    _, params2, meta = ckpt_lib.load_params(str(tmp_path / "p2"))
    assert meta["objective"]["trainable"] == "phase2+blocks"
    a, b = params1["trunk"]["block_0"], params2["trunk"]["block_0"]
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    for key in ("image_encoder", "image_tokenizer", "state_proj"):
        for x, y in zip(jax.tree_util.tree_leaves(params1[key]), jax.tree_util.tree_leaves(params2[key])):
            np.testing.assert_array_equal(x, y, err_msg=key)


def test_init_from_a_phase2_run_keeps_every_weight(tmp_path, dataset):
    """Fine-tuning: init_from a Phase II run keeps its policy (cross-attention, prompt projection,
    BC head), where init_from a Phase I run starts them fresh."""
    run(tcfg(tmp_path / "p1", dataset, steps=3))
    run(tcfg(tmp_path / "p2", dataset, phase=2, steps=3, init_from=str(tmp_path / "p1")))
    run(tcfg(tmp_path / "ft", dataset, phase=2, steps=1, lr=1e-12, init_from=str(tmp_path / "p2")))
    _, p2, _ = ckpt_lib.load_params(str(tmp_path / "p2"))
    _, ft, _ = ckpt_lib.load_params(str(tmp_path / "ft"))
    for key in ("bc_head", "prompt_proj", "trunk"):
        for a, b in zip(jax.tree_util.tree_leaves(p2[key]), jax.tree_util.tree_leaves(ft[key])):
            np.testing.assert_allclose(a, b, atol=1e-7, err_msg=key)
    # from the Phase I run instead, the trained BC head is not what the run starts from
    run(tcfg(tmp_path / "fresh", dataset, phase=2, steps=1, lr=1e-12, init_from=str(tmp_path / "p1")))
    _, fresh, _ = ckpt_lib.load_params(str(tmp_path / "fresh"))
    assert not np.allclose(fresh["bc_head"]["kernel"], p2["bc_head"]["kernel"])


def test_fine_tuning_a_checkpoint_of_other_shapes_is_refused_by_name():
    from dm_jax.model import init_params
    from train.loop import keep_all

    small = init_params(get_config("tiny", **MICRO), jax.random.PRNGKey(0))
    wide = init_params(get_config("tiny", **MICRO, text_prompt_dim=48), jax.random.PRNGKey(0))
    assert keep_all(small, small) is small
    with pytest.raises(ValueError, match=r"ckpt: parameter .*prompt_proj.* has shape"):
        keep_all(small, wide, path="ckpt")


@pytest.mark.slow
def test_tiny_phase1_then_phase2_loss_falls(tmp_path, dataset):
    """The issue's smoke run: the `tiny` preset, Phase I then Phase II, loss falling."""
    common = dict(model_overrides={}, batch_size=16, log_every=5, ckpt_every=1000, lr=1e-3)
    s1 = run(tcfg(tmp_path / "p1", dataset, steps=60, **common))
    l1 = losses(s1)
    assert np.mean(l1[-10:]) < 0.8 * np.mean(l1[:5]), l1
    s2 = run(tcfg(tmp_path / "p2", dataset, phase=2, steps=60, init_from=str(tmp_path / "p1"), **common))
    l2 = losses(s2)
    assert np.mean(l2[-10:]) < 0.8 * np.mean(l2[:5]), l2


def test_single_phase_variants_run(tmp_path, dataset):
    for variant in ("gato_ct", "jointly"):
        s = run(tcfg(tmp_path / variant, dataset, phase=2, variant=variant, steps=2, ckpt_every=2))
        assert np.isfinite(losses(s)).all()
        if variant == "jointly":
            assert {"loss_bc", "loss_forward", "loss_inverse", "loss_hindsight"} <= set(s["history"][-1])


def test_non_finite_loss_stops_and_keeps_last_good(tmp_path, dataset):
    from dm_jax.data import EpisodeDataset, make_loader

    class Poisoned:
        """The real loader, with NaN states from the 5th batch on."""

        def __init__(self, seed):
            self.inner = make_loader(
                [(EpisodeDataset(dataset), 1.0)], context=6, image_size=64, batch_size=4, seed=seed
            )
            self.steps_per_epoch, self.n = self.inner.steps_per_epoch, 0

        def __iter__(self):
            return self

        def __next__(self):
            b = next(self.inner)
            self.n += 1
            if self.n >= 5:
                b["state"] = np.full_like(b["state"], np.nan)
            return b

        def get_state(self):
            return self.inner.get_state()

        def set_state(self, s):
            self.inner.set_state(s)

    with pytest.raises(NonFiniteLoss, match=r"step 5 .*last good checkpoint is step 3"):
        run(tcfg(tmp_path / "nan", dataset), loader_factory=Poisoned)
    _, params, meta = ckpt_lib.load_params(str(tmp_path / "nan"))
    assert meta["step"] == 3
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params))


def test_checkpoint_config_mismatch_names_the_field(tmp_path, dataset):
    run(tcfg(tmp_path / "a", dataset, steps=1, ckpt_every=1))
    expected = get_config("tiny", layers=3, encoder={"depth": 1})
    with pytest.raises(ckpt_lib.CheckpointError, match=r"layers: 3 != 1"):
        ckpt_lib.load_params(str(tmp_path / "a"), expected)
    with pytest.raises(ckpt_lib.CheckpointError, match="does not exist"):
        ckpt_lib.load_params(str(tmp_path / "nowhere"))
    with pytest.raises(ckpt_lib.CheckpointError, match="layers"):
        run(tcfg(tmp_path / "a", dataset, steps=2, resume=True, model_overrides={"encoder": {"depth": 1}}))


def test_cli_gelu_option_reaches_the_checkpoint(tmp_path, dataset):
    """--gelu tanh is recorded in the checkpoint's config, and a mismatch names encoder.gelu."""
    from train.cli import main

    main(
        1,
        [
            "--workdir",
            str(tmp_path / "g"),
            "--data",
            dataset,
            "--steps",
            "1",
            "--batch-size",
            "2",
            "--gelu",
            "tanh",
            "--no-progress",
            "--ckpt-every",
            "1",
        ],
    )
    meta, _, _ = ckpt_lib.read_meta(str(tmp_path / "g"))
    assert meta["model_config"]["encoder"]["gelu"] == "tanh"
    with pytest.raises(ckpt_lib.CheckpointError, match="encoder.gelu"):
        ckpt_lib.load_params(str(tmp_path / "g"), get_config("tiny"))


DP_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from train.loop import TrainConfig, run
    cfg = TrainConfig(workdir=sys.argv[1], data=(sys.argv[2],), batch_size=8, steps=3, ckpt_every=100,
                      log_every=1, progress=False, model_overrides={"layers": 1, "encoder": {"depth": 1}},
                      lr=1e-3, augment=False)
    s = run(cfg)
    print("RESULT", json.dumps({"devices": jax.device_count(), "losses": [h["loss"] for h in s["history"]]}))
""")


@pytest.mark.slow
def test_data_parallel_on_4_host_devices_matches_1(tmp_path, dataset):
    out = {}
    for n in (1, 4):
        env = dict(
            os.environ,
            XLA_FLAGS=f"--xla_force_host_platform_device_count={n} --xla_cpu_use_fusion_emitters=false",
            PYTHONPATH=REPO,
        )
        res = subprocess.run(
            [sys.executable, "-c", DP_SCRIPT, str(tmp_path / f"dp{n}"), dataset],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        line = [l for l in res.stdout.splitlines() if l.startswith("RESULT")][-1]
        out[n] = json.loads(line[len("RESULT") :])
    assert out[1]["devices"] == 1 and out[4]["devices"] == 4
    np.testing.assert_allclose(out[4]["losses"], out[1]["losses"], rtol=2e-4)


def test_cli_help_and_bad_args(tmp_path, dataset):
    env = dict(os.environ, PYTHONPATH=REPO)
    for phase in (1, 2):
        res = subprocess.run(
            [sys.executable, "-m", f"train.phase{phase}", "--help"], env=env, capture_output=True, text=True, cwd=REPO
        )
        assert res.returncode == 0 and "--workdir" in res.stdout and "--variant" in res.stdout
    res = subprocess.run(
        [sys.executable, "-m", "train.phase2", "--workdir", str(tmp_path / "x"), "--data", dataset, "--steps", "1"],
        env=env,
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert res.returncode != 0 and "--init-from" in res.stderr
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "train.phase1",
            "--workdir",
            str(tmp_path / "y"),
            "--data",
            str(tmp_path / "missing"),
            "--steps",
            "1",
        ],
        env=env,
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert res.returncode != 0 and "missing" in res.stderr and "Traceback" not in res.stderr[-400:]


@pytest.mark.slow
def test_sigkilled_cli_run_resumes_to_the_same_losses(tmp_path, dataset):
    """A real kill (SIGKILL) mid-run, then `--resume`: the same losses as an unbroken run."""
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=REPO)
    args = [
        "--data",
        dataset,
        "--steps",
        "40",
        "--batch-size",
        "4",
        "--ckpt-every",
        "4",
        "--log-every",
        "1",
        "--lr",
        "1e-3",
        "--no-progress",
        "--no-augment",
    ]
    cmd = lambda wd, *extra: [sys.executable, "-m", "train.phase1", "--workdir", str(wd), *args, *extra]
    full = subprocess.run(cmd(tmp_path / "full"), env=env, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert full.returncode == 0, full.stderr[-2000:]
    proc = subprocess.Popen(
        cmd(tmp_path / "killed"), env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    ckpts = tmp_path / "killed" / "checkpoints"
    # (waits for the step-8 checkpoint for as long as the run lives: no deadline a loaded machine could miss)
    while proc.poll() is None and not (ckpts.exists() and any(p.name == "8" for p in ckpts.iterdir())):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (ckpts / "8").exists() and not (ckpts / "40").exists()
    res = subprocess.run(
        cmd(tmp_path / "killed", "--resume"), env=env, capture_output=True, text=True, cwd=REPO, timeout=600
    )
    assert res.returncode == 0, res.stderr[-2000:]
    read = lambda wd: {h["step"]: h["loss"] for h in map(json.loads, open(wd / "history.jsonl"))}
    a, b = read(tmp_path / "full"), read(tmp_path / "killed")
    assert max(b) == 40
    np.testing.assert_allclose([b[s] for s in range(30, 41)], [a[s] for s in range(30, 41)], rtol=1e-5, atol=1e-6)


def test_curriculum_stages_grow_the_masking_over_a_run_shorter_than_an_epoch(tmp_path, dataset, monkeypatch):
    """With curriculum_stages the hindsight curriculum runs over equal parts of the run's steps;
    without, a run of less than one epoch is one epoch, masked at the hardest level throughout."""
    from train import loop

    seen = []
    real = loop.hindsight_curriculum
    monkeypatch.setattr(loop, "hindsight_curriculum", lambda e, n, c: seen.append((e, n)) or real(e, n, c))
    run(tcfg(tmp_path / "staged", dataset, steps=8, ckpt_every=8, curriculum_stages=4))
    assert seen == [(0, 4), (0, 4), (1, 4), (1, 4), (2, 4), (2, 4), (3, 4), (3, 4)]
    seen.clear()
    run(tcfg(tmp_path / "epochs", dataset, steps=3, ckpt_every=8))
    assert seen == [(0, 1)] * 3
    with pytest.raises(ValueError, match="curriculum_stages must be >= 1"):
        run(tcfg(tmp_path / "bad", dataset, steps=2, curriculum_stages=0))


def test_weight_decay_applies_to_dense_and_conv_kernels_only():
    from dm_jax.model import init_params
    from train.loop import decay_mask

    params = jax.eval_shape(lambda: init_params(get_config("tiny"), jax.random.PRNGKey(0)))
    decays = {
        "/".join(str(getattr(k, "key", k)) for k in path): bool(d)
        for path, d in jax.tree_util.tree_leaves_with_path(decay_mask(params))
    }
    shapes = {
        "/".join(str(getattr(k, "key", k)) for k in path): x.shape
        for path, x in jax.tree_util.tree_leaves_with_path(params)
    }
    assert decays and all(d == name.endswith("/kernel") for name, d in decays.items())
    # rank >= 2 leaves that must not decay: q/k/v biases, embedding tables, the global token
    kept = [n for n, d in decays.items() if not d and len(shapes[n]) >= 2]
    assert any(n.endswith("/bias") for n in kept)
    assert any(n.endswith("/embedding") for n in kept)
    assert any(n.endswith("global_token") for n in kept)
    assert sum(decays.values()) == sum(n.endswith("/kernel") for n in shapes) > 0
