"""The prompt-feature cache (hits, invalidation, corruption), the goal-image fallback
warning, the encoder records in checkpoints, and the Phase II / evaluator integration."""

import logging
import os

import numpy as np
import pytest

from dm_jax import prompts
from dm_jax.prompts import (
    GoalImageFallbackWarning,
    PromptEncoderError,
    build_prompt_encoder,
    check_identity,
    encoder_for_checkpoint,
)
from dm_jax.prompts import clip as clip_lib
from dm_jax.prompts.cache import CacheWarning

# Widths below 64 imply one head (a file does not record head counts: width / 64, at least 1).
TINY = clip_lib.CLIPConfig(
    embed_dim=16,
    image_size=32,
    patch_size=16,
    vision_width=32,
    vision_layers=1,
    vision_heads=1,
    context=77,
    vocab_size=49408,
    text_width=32,
    text_heads=1,
    text_layers=1,
)
TEXTS = ["pick up the puck", "open the drawer", "pick up the puck"]


def openai_state_dict(cfg, seed):
    """A random state dict in the OpenAI CLIP layout (numpy, no torch needed)."""
    r = np.random.default_rng(seed)
    n = lambda *s: (r.standard_normal(s) * 0.05).astype(np.float32)
    sd = {
        "visual.conv1.weight": n(cfg.vision_width, 3, cfg.patch_size, cfg.patch_size),
        "visual.class_embedding": n(cfg.vision_width),
        "visual.positional_embedding": n(cfg.grid**2 + 1, cfg.vision_width),
        "visual.proj": n(cfg.vision_width, cfg.embed_dim),
        "token_embedding.weight": n(cfg.vocab_size, cfg.text_width),
        "positional_embedding": n(cfg.context, cfg.text_width),
        "text_projection": n(cfg.text_width, cfg.embed_dim),
        "logit_scale": np.float32(4.6),
    }
    for ln, w in (
        ("visual.ln_pre", cfg.vision_width),
        ("visual.ln_post", cfg.vision_width),
        ("ln_final", cfg.text_width),
    ):
        sd[f"{ln}.weight"], sd[f"{ln}.bias"] = 1 + n(w), n(w)
    for prefix, w, layers in (
        ("visual.transformer", cfg.vision_width, cfg.vision_layers),
        ("transformer", cfg.text_width, cfg.text_layers),
    ):
        for i in range(layers):
            p = f"{prefix}.resblocks.{i}"
            sd.update(
                {
                    f"{p}.attn.in_proj_weight": n(3 * w, w),
                    f"{p}.attn.in_proj_bias": n(3 * w),
                    f"{p}.attn.out_proj.weight": n(w, w),
                    f"{p}.attn.out_proj.bias": n(w),
                    f"{p}.ln_1.weight": 1 + n(w),
                    f"{p}.ln_1.bias": n(w),
                    f"{p}.ln_2.weight": 1 + n(w),
                    f"{p}.ln_2.bias": n(w),
                    f"{p}.mlp.c_fc.weight": n(4 * w, w),
                    f"{p}.mlp.c_fc.bias": n(4 * w),
                    f"{p}.mlp.c_proj.weight": n(w, 4 * w),
                    f"{p}.mlp.c_proj.bias": n(w),
                }
            )
    return sd


@pytest.fixture(scope="module")
def clip_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    paths = []
    for seed in (0, 1):
        p = str(d / f"tiny_clip_{seed}.npz")
        np.savez(p, **openai_state_dict(TINY, seed))
        paths.append(p)
    return paths


def counting(encoder, part="text"):
    calls = []
    tower = getattr(encoder, part)
    real = tower.compute
    tower.compute = lambda items: (calls.append(len(items)), real(items))[1]
    return calls


def test_text_cache_hits_and_layout(tmp_path):
    enc = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    calls = counting(enc)
    f1, m1 = enc.encode_texts(TEXTS)
    assert calls == [2]  # the duplicate text is encoded once
    assert f1.shape[0] == 3 and m1.sum(1).tolist() == [4, 3, 4]
    np.testing.assert_array_equal(f1[0], f1[2])
    files = sorted(os.listdir(tmp_path / enc.text_key))
    assert len(files) == 2 and all(f.endswith(".npz") and len(f) == 64 + 4 for f in files)
    # A new encoder with the same identity reads the files: no encoder call.
    again = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    calls2 = counting(again)
    f2, m2 = again.encode_texts(TEXTS)
    assert calls2 == [] and again.cache.hits == 3
    np.testing.assert_array_equal(f1, f2)
    # Another width is another encoder: its own folder, recomputed.
    other = build_prompt_encoder("hashed-words", hashed_dim=8, cache_dir=str(tmp_path))
    calls3 = counting(other)
    other.encode_texts(TEXTS[:1])
    assert calls3 == [1] and other.text_key != enc.text_key
    # Pooled prompts: one token per text.
    pooled = build_prompt_encoder("hashed-words", hashed_dim=16, pooled=True, cache_dir=str(tmp_path))
    fp, mp = pooled.encode_texts(TEXTS)
    assert fp.shape == (3, 1, 16) and mp.all()


def test_corrupt_cache_file_is_detected_and_recomputed(tmp_path, caplog):
    enc = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    want, _ = enc.encode_texts(TEXTS[:2])
    folder = tmp_path / enc.text_key
    a, b = sorted(folder.iterdir())
    a.write_bytes(a.read_bytes()[:40])  # truncated
    b_copy = b.read_bytes()
    fresh = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    calls = counting(fresh)
    with caplog.at_level(logging.WARNING), pytest.warns(CacheWarning, match=f"{a.name}.*corrupt"):
        got, _ = fresh.encode_texts(TEXTS[:2])
    assert calls == [1] and a.name in caplog.text
    np.testing.assert_array_equal(got, want)
    # The file was rewritten whole: the next reader hits.
    third = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    calls = counting(third)
    third.encode_texts(TEXTS[:2])
    assert calls == []
    # A valid file under the wrong name (another input's features) is caught too.
    a.write_bytes(b_copy)
    fourth = build_prompt_encoder("hashed-words", hashed_dim=16, cache_dir=str(tmp_path))
    calls = counting(fourth)
    with pytest.warns(CacheWarning, match="written for"):
        got, _ = fourth.encode_texts(TEXTS[:2])
    assert calls == [1]
    np.testing.assert_array_equal(got, want)


def test_unwritable_cache_warns_and_keeps_going(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    enc = build_prompt_encoder("hashed-words", hashed_dim=8, cache_dir=str(blocker / "cache"))
    with pytest.warns(CacheWarning, match="not writable"):
        f, _ = enc.encode_texts(["a b"])
    assert f.shape == (1, 2, 8)


def test_clip_encoder_cache_is_keyed_by_weights(tmp_path, clip_files):
    if not _have_bpe():
        pytest.skip("no CLIP BPE vocabulary installed")
    images = np.random.default_rng(0).integers(0, 256, (3, 40, 40, 3), np.uint8)
    images[2] = images[0]
    a = build_prompt_encoder("clip", clip_files[0], cache_dir=str(tmp_path))
    assert (a.text_dim, a.image_dim, a.image_source) == (32, 32, "clip")
    ta, ia = counting(a, "text"), counting(a, "image")
    fa, ma = a.encode_texts(TEXTS)
    ga, gm = a.encode_images(images)
    assert ta == [2] and ia == [2] and ga.shape == (3, 4, 32) and gm.all()
    assert ma.sum(1).tolist() == [6, 5, 6]  # SOT + 4 words + EOT; SOT + 3 + EOT
    np.testing.assert_array_equal(ga[0], ga[2])
    # The same weights again: everything from the cache.
    a2 = build_prompt_encoder("clip", clip_files[0], cache_dir=str(tmp_path))
    ta2, ia2 = counting(a2, "text"), counting(a2, "image")
    a2.encode_texts(TEXTS), a2.encode_images(images)
    assert ta2 == [] and ia2 == []
    # Other weights: another key, recomputed, other features.
    b = build_prompt_encoder("clip", clip_files[1], cache_dir=str(tmp_path))
    tb, ib = counting(b, "text"), counting(b, "image")
    fb, _ = b.encode_texts(TEXTS)
    gb, _ = b.encode_images(images)
    assert tb == [2] and ib == [2] and b.text_key != a.text_key and b.image_key != a.image_key
    assert np.abs(fb - fa).max() > 1e-3 and np.abs(gb - ga).max() > 1e-3
    diffs = prompts.identity_diffs(a.identity, b.identity)
    assert any(d.startswith("text.weights_sha256") for d in diffs) and any(
        d.startswith("image.weights_sha256") for d in diffs
    )
    # Pooled: 16-d CLIP embeddings, one token.
    p = build_prompt_encoder("clip", clip_files[0], pooled=True, cache_dir=str(tmp_path))
    assert p.encode_images(images)[0].shape == (3, 1, 16) and p.encode_texts(TEXTS)[0].shape == (3, 1, 16)


def _have_bpe():
    from dm_jax.prompts import bpe

    try:
        bpe.find_vocab()
        return True
    except bpe.TokenizerError:
        return False


def test_goal_image_fallback_warns_and_errors(caplog):
    enc = build_prompt_encoder("hashed-words", hashed_dim=8)
    assert enc.image_dim is None and enc.image_source == "phase1-encoder" and enc.image_graph_fn() is None
    with caplog.at_level(logging.WARNING), pytest.warns(GoalImageFallbackWarning, match="Phase I image encoder"):
        enc.note_goal_images()
    assert "no CLIP weights" in caplog.text
    with pytest.raises(PromptEncoderError, match="no image tower"):
        enc.encode_images(np.zeros((1, 8, 8, 3), np.uint8))
    with pytest.raises(PromptEncoderError, match="needs --clip-weights"):
        build_prompt_encoder("clip")
    with pytest.raises(PromptEncoderError, match="valid: minilm, clip, hashed-words"):
        build_prompt_encoder("bert")
    with pytest.raises(PromptEncoderError, match="does not exist"):
        build_prompt_encoder("hashed-words", "/nonexistent/clip.pt")
    with pytest.raises(PromptEncoderError, match="must be strings"):
        enc.encode_texts([3])


def test_identity_check_names_the_field():
    a = build_prompt_encoder("hashed-words", hashed_dim=8).identity
    b = build_prompt_encoder("hashed-words", hashed_dim=16).identity
    check_identity(a, a)
    with pytest.raises(PromptEncoderError, match=r"text\.dim: 16 \(checkpoint\) != 8 \(now\)"):
        check_identity(a, b)
    with pytest.raises(PromptEncoderError, match="records no prompt encoder"):
        check_identity(a, None)
    with pytest.raises(PromptEncoderError, match="text.name: 'hashed-words' .* 'minilm'"):
        encoder_for_checkpoint({"prompt_encoder": a}, prompt_encoder="minilm")


# ------------------------------------------------------------------ training / evaluation integration
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from dm_jax.data import write_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic"
    write_synthetic_dataset(root, 12, seed=0, frame_size=64, max_len=10)
    return str(root)


def _tcfg(workdir, data, **kw):
    from train.loop import TrainConfig

    base = dict(
        workdir=str(workdir),
        data=(data,),
        batch_size=4,
        steps=2,
        ckpt_every=2,
        log_every=1,
        progress=False,
        model_overrides={"layers": 1, "encoder": {"depth": 1}},
        lr=1e-3,
        phase=2,
        variant="il_only",
    )
    base.update(kw)
    return TrainConfig(**base)


def test_phase2_with_clip_caches_records_and_checks(tmp_path, dataset, clip_files):
    from dm_jax import checkpoint as ckpt_lib
    from train.loop import run

    if not _have_bpe():
        pytest.skip("no CLIP BPE vocabulary installed")
    s = run(_tcfg(tmp_path / "clip", dataset, prompt_encoder="clip", clip_weights=clip_files[0]))
    assert np.isfinite([h["loss"] for h in s["history"]]).all()
    cfg, params, meta = ckpt_lib.load_params(str(tmp_path / "clip"))
    assert (cfg.text_prompt_dim, cfg.image_prompt_dim) == (32, 32)
    assert params["goal_proj"]["kernel"].shape == (32, cfg.d_model)
    ident = meta["prompt_encoder"]
    assert ident["text"]["name"] == "clip" and ident["image"]["name"] == "clip-image"
    # Features were cached next to the dataset, for texts and goal images.
    cache = os.path.join(dataset, "prompt_cache")
    enc = encoder_for_checkpoint(meta)
    for key in (enc.text_key, enc.image_key):
        assert [f for f in os.listdir(os.path.join(cache, key)) if f.endswith(".npz")], key
    # Resuming with other weights is refused, naming the field.
    with pytest.raises(ckpt_lib.CheckpointError, match="text.weights_sha256"):
        run(_tcfg(tmp_path / "clip", dataset, prompt_encoder="clip", clip_weights=clip_files[1], steps=4, resume=True))
    # Evaluators rebuild the recorded encoder; other weights are refused.
    with pytest.raises(PromptEncoderError, match="image.weights_sha256"):
        encoder_for_checkpoint(meta, clip_weights=clip_files[1], parts=("image",))
    # The maze policy with CLIP goal features, inside the jitted rollout.
    from dm_jax.agent import Agent
    from envs.maze import MazeConfig, MazeEnv
    from eval.habitat import episode_records
    from eval.rollout import model_policy

    env = MazeEnv.from_names(("Convoy",), MazeConfig(max_steps=4))
    pol = model_policy(Agent.load(str(tmp_path / "clip")), env)
    recs = episode_records(env, [pol], episodes=2, seeds=1, difficulties=("easy",))
    assert len(recs) == 2


def test_phase2_default_text_encoder_and_fallback_warning(tmp_path, dataset):
    from dm_jax import checkpoint as ckpt_lib
    from train.loop import run

    run(_tcfg(tmp_path / "hw", dataset, prompt_encoder="hashed-words"))
    cfg, _, meta = ckpt_lib.load_params(str(tmp_path / "hw"))
    assert meta["prompt_encoder"]["image"] == {"name": "phase1-encoder"}
    assert cfg.image_prompt_dim == cfg.encoder.width and cfg.text_prompt_dim == 384
    with pytest.raises(ckpt_lib.CheckpointError, match="text.name"):
        run(_tcfg(tmp_path / "hw", dataset, prompt_encoder="minilm", steps=4, resume=True))
    from train.cli import main

    with pytest.raises(SystemExit, match="needs --clip-weights"):
        main(
            2,
            [
                "--workdir",
                str(tmp_path / "x"),
                "--data",
                dataset,
                "--steps",
                "1",
                "--variant",
                "il_only",
                "--prompt-encoder",
                "clip",
            ],
        )
    assert prompts.DEFAULT_TEXT_ENCODER == "minilm"


def test_prepare_batch_goal_images_clip_or_fallback(clip_files):
    from dm_jax.batches import prepare_batch
    from dm_jax.config import get_config
    from dm_jax.objectives import get_objective

    cfg, obj = get_config("tiny"), get_objective("il_only", 2)
    r = np.random.default_rng(0)
    batch = {
        "state": np.zeros((2, 6, 44), np.float32),
        "prompt_image": r.integers(0, 256, (2, 64, 64, 3), np.uint8),
        "domain": np.array([1, 0], np.int32),
        "prompt_id": np.array([0, -1], np.int32),
    }
    enc = build_prompt_encoder("hashed-words", hashed_dim=8)
    table = prompts.TextPromptTable(["go left"], enc)
    with pytest.warns(GoalImageFallbackWarning, match="Phase I image encoder"):
        out = prepare_batch(batch, obj, cfg, table, enc)
    assert "prompt_image" in out and out["prompt_image_mask"].tolist() == [True, False]
    assert out["prompt_features"].shape == (2, 2, 8) and out["prompt_mask"].tolist() == [[True, True], [False, False]]
    with_clip = build_prompt_encoder("hashed-words", clip_files[0], hashed_dim=8)
    out = prepare_batch(batch, obj, cfg, table, with_clip)
    assert "prompt_image" not in out and out["prompt_image_features"].shape == (2, 4, 32)
