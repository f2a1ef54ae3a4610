"""Model shapes, leakage (what a prediction may not depend on), padding and policy parity."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dm_jax import objectives as O
from dm_jax import policy as policy_lib
from dm_jax import tokenize
from dm_jax.config import get_config
from dm_jax.image_ops import resize_jnp, resize_np
from dm_jax.model import DualMind, init_params, param_count

CFG = get_config("tiny")
T, S = CFG.context, CFG.encoder.image_size


@pytest.fixture(scope="module")
def setup():
    model = DualMind(CFG)
    params = init_params(CFG, jax.random.PRNGKey(0))
    return model, params


def make_batch(seed=0, b=2):
    r = np.random.default_rng(seed)
    return dict(
        image=jnp.asarray(r.integers(0, 256, (b, T, S, S, 3)), jnp.uint8),
        state=jnp.asarray(r.normal(size=(b, T, 44)), jnp.float32),
        action=jnp.asarray(r.uniform(-1, 1, (b, T, 5)), jnp.float32),
        timestep=jnp.broadcast_to(jnp.arange(T), (b, T)),
        step_mask=jnp.ones((b, T), bool),
        prompt_image=jnp.asarray(r.integers(0, 256, (b, S, S, 3)), jnp.uint8),
    )


def passes(model, params, batch, prompt_mode="none"):
    """Causal, inverse-pass and BC outputs, dropout off."""
    ap = lambda m, *a: model.apply({"params": params}, *a, method=m)
    obs = ap(DualMind.encode_obs, batch["image"], batch["state"])
    tokens = ap(DualMind.sequence, obs, ap(DualMind.embed_actions, batch["action"]), batch["timestep"])
    prompt = pmask = None
    if prompt_mode != "none":
        prompt, pmask = O.prompt_inputs(model, params, batch)
    h = ap(DualMind.run_trunk, tokens, "main", batch["step_mask"], prompt, pmask, prompt_mode)
    h_inv = ap(DualMind.run_trunk, tokens, "inverse", batch["step_mask"], prompt, pmask, prompt_mode)
    return dict(
        bc=ap(DualMind.bc_logits, h), inv=ap(DualMind.inverse_logits, h, h_inv), fwd=ap(DualMind.forward_prediction, h)
    )


@pytest.mark.parametrize("tok,n_obs", [("multi", CFG.image_tokens + 1), ("single", 2), ("state_only", 1)])
def test_obs_token_shapes(tok, n_obs):
    cfg = get_config("tiny", tokenization=tok)
    model = DualMind(cfg)
    params = init_params(cfg, jax.random.PRNGKey(0))
    b = make_batch()
    obs = model.apply({"params": params}, b["image"], b["state"], method=DualMind.encode_obs)
    assert obs.shape == (2, T, n_obs, cfg.d_model)
    if tok == "state_only":
        assert "image_encoder" not in params


def test_vit_tokens_and_paper_sizes(setup):
    model, params = setup
    feats = model.apply({"params": params}, make_batch()["image"][:, 0], method=DualMind.image_features)
    assert feats.shape == (2, CFG.encoder.num_patches + 1, CFG.encoder.width)
    paper = jax.eval_shape(lambda: init_params(get_config("paper"), jax.random.PRNGKey(0)))
    # ViT-B/16 with a global token and no learned position embedding or head.
    assert 85.5e6 < param_count(paper["image_encoder"]) < 85.8e6
    # One causal block and one cross-attention layer of D=512: 12 D^2 + biases/LN each.
    assert 3.14e6 < param_count(paper["trunk"]["block_0"]) < 3.16e6
    assert param_count(paper["trunk"]["xattn_0"]) == param_count(paper["trunk"]["block_0"])


def test_bc_and_inverse_do_not_see_the_predicted_action(setup):
    model, params = setup
    b = make_batch()
    base = passes(model, params, b, "xattn")
    t = 3
    b2 = dict(b, action=b["action"].at[:, t].set(-b["action"][:, t]))
    assert not np.array_equal(tokenize.encode_action(b["action"][:, t]), tokenize.encode_action(b2["action"][:, t]))
    out = passes(model, params, b2, "xattn")
    # BC at steps <= t and inverse dynamics of a_t (pair t, t+1) are unchanged...
    np.testing.assert_allclose(out["bc"][:, : t + 1], base["bc"][:, : t + 1], atol=1e-5)
    np.testing.assert_allclose(out["inv"][:, t], base["inv"][:, t], atol=1e-5)
    # ...while later predictions do depend on a_t (the test can fail).
    assert np.abs(out["bc"][:, t + 1] - base["bc"][:, t + 1]).max() > 1e-4


def test_hindsight_prediction_does_not_see_the_masked_action(setup):
    model, params = setup
    b = make_batch()
    ap = lambda m, *a: model.apply({"params": params}, *a, method=m)

    def hindsight(action, act_m, obs_m):
        obs = ap(DualMind.encode_obs, b["image"], b["state"])
        act = ap(DualMind.embed_actions, action)
        mv = params["mask_embed"]
        obs = jnp.where(obs_m[..., None, None], mv, obs)
        act = jnp.where(act_m[..., None], mv, act)
        h = ap(DualMind.run_trunk, ap(DualMind.sequence, obs, act, b["timestep"]), "bidirectional", b["step_mask"])
        return ap(DualMind.hindsight_logits, h)

    act_m, obs_m = O.draw_hindsight_masks(jax.random.PRNGKey(3), b["step_mask"], 2, 1)
    assert (act_m.sum(-1) == 2).all() and (obs_m.sum(-1) == 1).all() and not (obs_m & ~act_m).any()
    flipped = jnp.where(act_m[..., None], -b["action"], b["action"])
    np.testing.assert_allclose(hindsight(flipped, act_m, obs_m), hindsight(b["action"], act_m, obs_m), atol=1e-5)
    # An unmasked action does influence the predictions (bidirectional pass).
    other = jnp.where(act_m[..., None], b["action"], -b["action"])
    assert np.abs(hindsight(other, act_m, obs_m) - hindsight(b["action"], act_m, obs_m)).max() > 1e-4


def test_left_padding_is_invisible(setup):
    model, params = setup
    b = make_batch()
    b["step_mask"] = jnp.array([[False, False] + [True] * (T - 2)] * 2)
    base = passes(model, params, b, "xattn")
    r = np.random.default_rng(9)
    b2 = dict(
        b,
        image=b["image"].at[:, :2].set(jnp.asarray(r.integers(0, 256, (2, 2, S, S, 3)), jnp.uint8)),
        action=b["action"].at[:, :2].set(0.3),
    )
    out = passes(model, params, b2, "xattn")
    np.testing.assert_allclose(out["bc"][:, 2:], base["bc"][:, 2:], atol=1e-5)


def test_prompt_changes_prediction_and_prefix_mode(setup):
    model, params = setup
    b = make_batch()
    for mode in ("xattn", "prefix"):
        a = passes(model, params, b, mode)["bc"]
        c = passes(model, params, dict(b, prompt_image=255 - b["prompt_image"]), mode)["bc"]
        assert np.abs(a - c).max() > 1e-4, mode
    with pytest.raises(ValueError, match="text_prompt_dim"):
        model.apply({"params": params}, jnp.zeros((1, 2, CFG.text_prompt_dim + 1)), method=DualMind.project_prompt)
    with pytest.raises(ValueError, match="image_prompt_dim"):
        model.apply({"params": params}, jnp.zeros((1, 2, CFG.image_prompt_dim + 1)), method=DualMind.project_goal)


def test_policy_matches_the_training_forward_pass(setup):
    """Acting step by step with the rolling context gives the BC argmax of a full window."""
    model, params = setup
    obj = O.get_objective("il_only", 2)
    b = make_batch(seed=4, b=3)
    full = passes(model, params, b, "xattn")["bc"]  # [3, T, 5, 256]
    act = policy_lib.make_act(model, obj, "metaworld", greedy=True)
    ctx = policy_lib.init_context(model, 3)
    prompt = policy_lib.make_prompt(model, params, {"prompt_image": b["prompt_image"]})
    taken = []
    for t in range(T):
        # Feed the actions of the window (decoded bin centres encode to the same tokens).
        obs = dict(image=b["image"][:, t], state=b["state"][:, t], timestep=b["timestep"][:, t])
        env_a, vec, ctx = act(params, ctx, obs, prompt, jax.random.PRNGKey(t))
        taken.append(vec)
        ctx = ctx.replace(action=ctx.action.at[:, -1].set(b["action"][:, t]))
    greedy = tokenize.decode_action(jnp.argmax(full[:, -1], -1)).at[..., 0].set(0.0)
    np.testing.assert_allclose(taken[-1], greedy, atol=1e-6)
    assert env_a.shape == (3, 4)


def test_policy_maze_and_hindsight_heads(setup):
    model, params = setup
    for variant in ("il_only", "smart_only"):
        obj = O.get_objective(variant, 2)
        act = policy_lib.make_act(model, obj, "maze", greedy=False)
        ctx = policy_lib.init_context(model, 4)
        prompt = policy_lib.make_prompt(
            model, params, {"prompt_image": jnp.zeros((4, 224, 224, 3), jnp.uint8)[:, :S, :S]}
        )
        obs = dict(
            image=jnp.zeros((4, 224, 224, 3), jnp.uint8), state=jnp.zeros((4, 44)), timestep=jnp.zeros(4, jnp.int32)
        )
        a, vec, ctx = act(params, ctx, obs, prompt, jax.random.PRNGKey(0))
        assert a.dtype == jnp.int32 and a.shape == (4,) and ((a >= 0) & (a < 4)).all()
        assert np.allclose(vec[:, 0], a / 5.0)
        assert bool(ctx.step_mask[:, -1].all()) and not bool(ctx.step_mask[:, 0].any())
    ctx = policy_lib.reset_context(ctx, jnp.array([True, False, True, False]))
    assert ctx.step_mask[:, -1].tolist() == [False, True, False, True]


def test_resize_numpy_and_jax_agree():
    r = np.random.default_rng(0)
    img = r.integers(0, 256, (2, 224, 224, 3)).astype(np.uint8)
    a, b = resize_np(img, 64), np.asarray(resize_jnp(jnp.asarray(img), 64))
    assert a.shape == (2, 64, 64, 3) and np.abs(a.astype(int) - b.astype(int)).max() <= 1
    # The loader's OpenCV resize is the same map (train/eval preprocessing parity).
    from dm_jax.data.loader import resize_frames

    for size in (64, 112, 160):
        c = resize_frames(img, size)
        d = np.asarray(resize_jnp(jnp.asarray(img), size))
        assert np.abs(c.astype(int) - d.astype(int)).max() <= 1, size
    flat = np.full((1, 224, 224, 3), 77, np.uint8)
    assert (resize_np(flat, 64) == 77).all() and (resize_np(flat[:, :100, :100], 224) == 77).all()
    assert resize_np(img, 64, box=(10.0, 20.0, 180.0, 190.0)).shape == (2, 64, 64, 3)


def test_config_errors():
    with pytest.raises(ValueError, match="valid presets"):
        get_config("huge")
    with pytest.raises(ValueError, match="tokenization"):
        get_config("tiny", tokenization="pixels")
    with pytest.raises(ValueError, match="valid variants"):
        O.get_objective("gato", 2)
    with pytest.raises(ValueError, match="no phase 1"):
        O.get_objective("il_only", 1)
    assert dataclasses.replace(CFG) == CFG and hash(CFG) == hash(get_config("tiny"))


def test_hindsight_curriculum_matches_spec():
    # C = 6, E = 10: k_actions = max(1, floor(6 (e+1) / 10)), k_obs = min(3, that).
    got = [O.hindsight_curriculum(e, 10, 6) for e in range(10)]
    assert got == [(1, 1), (1, 1), (1, 1), (2, 2), (3, 3), (3, 3), (4, 3), (4, 3), (5, 3), (6, 3)]
    assert O.hindsight_curriculum(0, 1, 6) == (6, 3)


def test_ema_target_is_a_copy_and_moves_by_tau(setup):
    _, params = setup
    target = O.init_target(params)
    assert set(target) == {"image_encoder", "image_tokenizer", "state_proj"}
    online = jax.tree_util.tree_map(lambda x: x + 1.0, params)
    new = O.ema_update(target, online, 0.005)
    k_old = target["state_proj"]["kernel"]
    np.testing.assert_allclose(new["state_proj"]["kernel"], k_old + 0.005, rtol=1e-6, atol=1e-6)
    assert new["state_proj"]["kernel"] is not online["state_proj"]["kernel"]


def test_forward_dynamics_loss_is_mse_to_the_ema_encoding_of_the_next_step(setup):
    """The loss by hand: causal pass -> forward head at t, against the EMA target's tokens of
    step t+1 (a different target than the online encoder), over valid pairs only."""
    model, params = setup
    target = jax.tree_util.tree_map(lambda x: x * 0.9 + 0.01, O.init_target(params))
    batch = make_batch(3)
    batch["step_mask"] = batch["step_mask"].at[0, :2].set(False)  # left padding in sample 0
    obj = dataclasses.replace(O.get_objective("dualmind", 1), losses=("forward",))
    loss, _ = O.loss_fn(params, batch, jax.random.PRNGKey(0), model=model, obj=obj, target_obs=target, train=False)
    ap = lambda p, m, *a: model.apply({"params": p}, *a, method=m)
    obs = ap(params, DualMind.encode_obs, batch["image"], batch["state"])
    tokens = ap(params, DualMind.sequence, obs, ap(params, DualMind.embed_actions, batch["action"]), batch["timestep"])
    h = ap(params, DualMind.run_trunk, tokens, "main", batch["step_mask"], None, None, "none")
    pred = ap(params, DualMind.forward_prediction, h)[:, :-1]
    tgt = ap({**params, **target}, DualMind.encode_obs, batch["image"], batch["state"])[:, 1:]
    mse = ((pred - tgt) ** 2).mean((-1, -2))
    valid = batch["step_mask"][:, :-1] & batch["step_mask"][:, 1:]
    want = (mse * valid).sum() / valid.sum()
    np.testing.assert_allclose(float(loss), float(want), rtol=1e-5)
    assert abs(float(want) - float((mse * 1.0).mean())) > 1e-6  # the mask matters here


def test_privileged_state_is_hidden_from_the_model_and_is_the_aux_target():
    """privileged_state=3: the first 3 state entries change no prediction (the policy never
    sees them), and Phase II adds privileged_weight x the MSE of the head's reading of them,
    whose head trains with the Phase II set."""
    cfg = dataclasses.replace(CFG, privileged_state=3, privileged_weight=0.5)
    model, params = DualMind(cfg), init_params(cfg, jax.random.PRNGKey(0))
    batch = make_batch(4)
    other = dict(batch, state=batch["state"].at[..., :3].add(5.0))
    bc = lambda b: passes(model, params, b, "xattn")["bc"]
    np.testing.assert_array_equal(bc(batch), bc(other))
    moved = dict(batch, state=batch["state"].at[..., 3].add(5.0))  # a visible entry still matters
    assert not np.allclose(bc(batch), bc(moved))

    obj = O.get_objective("dualmind", 2)
    rng = jax.random.PRNGKey(0)
    loss, m = O.loss_fn(params, batch, rng, model=model, obj=obj, train=False)
    loss_other, m_other = O.loss_fn(params, other, rng, model=model, obj=obj, train=False)
    np.testing.assert_allclose(float(m["loss_bc"]), float(m_other["loss_bc"]), rtol=1e-6)
    assert float(m_other["loss_privileged"]) > float(m["loss_privileged"])  # the target moved, not the input
    np.testing.assert_allclose(float(loss), float(m["loss_bc"]) + 0.5 * float(m["loss_privileged"]), rtol=1e-5)
    # by hand: the head at each step's state token against the hidden entries
    ap = lambda meth, *a: model.apply({"params": params}, *a, method=meth)
    obs = ap(DualMind.encode_obs, batch["image"], batch["state"])
    tokens = ap(DualMind.sequence, obs, ap(DualMind.embed_actions, batch["action"]), batch["timestep"])
    prompt, pmask = O.prompt_inputs(model, params, batch)
    h = ap(DualMind.run_trunk, tokens, "main", batch["step_mask"], prompt, pmask, "xattn")
    want = ((ap(DualMind.privileged_prediction, h) - batch["state"][..., :3]) ** 2).mean()
    np.testing.assert_allclose(float(m["loss_privileged"]), float(want), rtol=1e-5)
    labels = O.trainable_labels(params, cfg, obj)
    assert set(jax.tree_util.tree_leaves(labels["privileged_head"])) == {"train"}
    p1_obj = O.get_objective("dualmind", 1)
    _, p1 = O.loss_fn(params, batch, rng, model=model, obj=p1_obj, target_obs=O.init_target(params), train=False)
    assert "loss_privileged" not in p1  # no BC, no goal to locate: Phase I has no such term
    with pytest.raises(ValueError, match="privileged_state"):
        dataclasses.replace(CFG, privileged_state=45)
    assert "privileged_head" not in init_params(CFG, jax.random.PRNGKey(0))  # off by default


def test_param_report_phase_counts():
    from dm_jax.param_report import param_report

    rep = param_report("paper")
    c, ph = rep["components"], rep["phases"]
    assert ph["phase2"]["trainable"] == (c["trunk.cross_attention"] + c["prompt_proj"] + c["goal_proj"] + c["bc_head"])
    assert ph["phase2+blocks"]["trainable"] == ph["phase2"]["trainable"] + c["trunk.causal_blocks"]
    # Phase I trains everything but cross-attention, the prompt projection, the BC head and
    # the fixed position table.
    pos = 196 * 768
    assert ph["phase1"]["trainable"] == rep["total"] - ph["phase2"]["trainable"] - pos
    assert 150e6 < ph["phase1"]["trainable"] < 151e6 and 51e6 < ph["phase2+blocks"]["trainable"] < 52e6


@pytest.mark.parametrize("multiple", [8, 64])
def test_encoder_pads_once_for_cudnn(setup, monkeypatch, multiple):
    """With DM_JAX_ATTENTION=cudnn the encoder pads its tokens once to the pad multiple and
    every layer's attention sees the padded length with the real one as its valid count;
    the tokens equal plain attention's. XLA stands in for cuDNN on the CPU."""
    from dm_jax import vit

    model, params = setup
    b = make_batch(5, b=1)
    enc = lambda: model.apply({"params": params}, b["image"], b["state"], method=DualMind.encode_obs)
    ref = enc()
    seen = []

    def xla_masked(q, k, v, valid_tokens):
        seen.append((q.shape[1], valid_tokens))
        lens = jnp.full((q.shape[0],), valid_tokens, jnp.int32)
        return jax.nn.dot_product_attention(q, k, v, query_seq_lengths=lens, key_value_seq_lengths=lens)

    monkeypatch.setattr(vit, "cudnn_attention", xla_masked)
    monkeypatch.setenv("DM_JAX_ATTENTION", "cudnn")
    monkeypatch.setenv("DM_JAX_ATTENTION_PAD", str(multiple))
    out = enc()
    cfg = model.cfg.encoder
    tokens = cfg.grid**2 + 1
    assert seen and set(seen) == {(tokens + (-tokens % multiple), tokens)} and len(seen) == cfg.depth
    assert tokens % multiple, "the tiny preset's token count must need padding for this test"
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-2, rtol=1e-2)  # q, k, v in bf16


def fake_cuda_device(monkeypatch):
    """Make dm_jax.vit see one CUDA GPU of compute capability 9.0 (its checks only)."""
    import types

    from dm_jax import vit

    device = types.SimpleNamespace(
        compute_capability="9.0", client=types.SimpleNamespace(platform_version="PJRT C API\ncuda 12080")
    )
    monkeypatch.setattr(vit.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(vit.jax, "local_devices", lambda: [device])
    return device


def test_attention_backend_resolution(monkeypatch):
    """Unset, the encoder uses cuDNN's fused attention only where it can run (a CUDA GPU of
    compute capability >= 8.0, 16-bit compute, head dim a multiple of 8), else XLA's;
    DM_JAX_ATTENTION overrides. A fake device stands in for the GPU."""
    from dm_jax import vit

    monkeypatch.delenv("DM_JAX_ATTENTION", raising=False)
    assert vit.resolve_attention(jnp.bfloat16, 64) == "xla"  # this CPU
    device = fake_cuda_device(monkeypatch)
    assert vit.resolve_attention(jnp.bfloat16, 64) == "cudnn"
    assert vit.resolve_attention(jnp.float16, 64) == "cudnn"
    assert vit.resolve_attention(jnp.float32, 64) == "xla"
    assert vit.resolve_attention(jnp.bfloat16, 12) == "xla"
    monkeypatch.setenv("DM_JAX_ATTENTION", "pallas")
    assert vit.resolve_attention(jnp.bfloat16, 64) == "pallas"
    monkeypatch.delenv("DM_JAX_ATTENTION")
    device.compute_capability = "7.5"
    assert vit.resolve_attention(jnp.bfloat16, 64) == "xla"
    device.compute_capability, device.client.platform_version = "9.0", "rocm 6.2"
    assert vit.resolve_attention(jnp.bfloat16, 64) == "xla"


def test_automatic_cudnn_falls_back_to_xla_when_refused(setup, monkeypatch):
    """Where cuDNN was chosen automatically and JAX's checks refuse the call, the encoder
    runs XLA's attention on the same padded tokens (same result); asked for by name, the
    refusal is raised."""
    from dm_jax import vit

    model, params = setup
    b = make_batch(5, b=1)
    enc = lambda: model.apply({"params": params}, b["image"], b["state"], method=DualMind.encode_obs)
    monkeypatch.delenv("DM_JAX_ATTENTION", raising=False)
    ref = enc()

    def refuse(*args, **kwargs):
        raise NotImplementedError("Unsupported sequence length (test)")

    monkeypatch.setattr(vit, "cudnn_attention", refuse)
    monkeypatch.setattr(vit, "cudnn_attention_available", lambda dtype, head_dim: True)
    out = enc()  # automatic: cuDNN chosen, refused, XLA used
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-2, rtol=1e-2)
    monkeypatch.setenv("DM_JAX_ATTENTION", "cudnn")
    with pytest.raises(NotImplementedError, match="test"):
        enc()


def test_attention_pad_knob(monkeypatch):
    from dm_jax.vit import attention_pad_multiple

    monkeypatch.delenv("DM_JAX_ATTENTION_PAD", raising=False)
    assert attention_pad_multiple() == 8
    monkeypatch.setenv("DM_JAX_ATTENTION_PAD", "64")
    assert attention_pad_multiple() == 64
    monkeypatch.setenv("DM_JAX_ATTENTION_PAD", "zero")
    with pytest.raises(ValueError, match="DM_JAX_ATTENTION_PAD"):
        attention_pad_multiple()


@pytest.mark.parametrize("groups,features", [(4, 16), (1, 8)])
def test_pointwise_equals_grouped_1x1_conv(groups, features):
    """TokenLearner's 1x1 (grouped) convolutions as an einsum: same parameters, same outputs
    as flax's nn.Conv, so converted and older checkpoints load unchanged."""
    import flax.linen as nn

    from dm_jax.tokenlearner import Pointwise

    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 5, 16))
    conv = nn.Conv(features, (1, 1), feature_group_count=groups, use_bias=False)
    params = conv.init(jax.random.PRNGKey(1), x)
    ours = Pointwise(features, groups)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, params)
    np.testing.assert_allclose(ours.apply(params, x), conv.apply(params, x), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="groups"):
        Pointwise(6, 4).init(jax.random.PRNGKey(1), x)


def test_pallas_attention_matches_plain_attention_and_its_gradient():
    """The Pallas flash-attention path (padded, padding in its own segment), run by Pallas'
    interpreter on CPU: same output and same gradients as plain attention."""
    from dm_jax.vit import pallas_attention

    q, k, v = (jax.random.normal(jax.random.PRNGKey(i), (2, 37, 2, 16)) for i in range(3))
    ref = jax.nn.dot_product_attention(q, k, v)
    out = pallas_attention(q, k, v, block=32)
    assert out.shape == ref.shape and float(jnp.abs(out - ref).max()) < 1e-5
    loss = lambda fn: lambda *a: (fn(*a) * ref).sum()
    g_ref = jax.grad(loss(jax.nn.dot_product_attention), argnums=(0, 1, 2))(q, k, v)
    g = jax.grad(loss(lambda *a: pallas_attention(*a, block=32)), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g, g_ref):
        assert float(jnp.abs(a - b).max()) < 1e-4


def test_lean_attention_matches_plain_attention_and_its_gradient():
    """The lean path's hand-written backward: in float32 it equals autodiff through plain
    attention; in bf16 (score tensors stored in bf16) it stays within bf16 rounding."""
    from dm_jax.vit import lean_attention

    q, k, v = (jax.random.normal(jax.random.PRNGKey(i), (2, 37, 3, 16)) for i in range(3))
    w = jax.random.normal(jax.random.PRNGKey(9), q.shape)
    loss = lambda fn: lambda *a: (fn(*a).astype(jnp.float32) * w).sum()
    ref = jax.nn.dot_product_attention(q, k, v)
    g_ref = jax.grad(loss(jax.nn.dot_product_attention), argnums=(0, 1, 2))(q, k, v)
    np.testing.assert_allclose(lean_attention(q, k, v), ref, atol=1e-5)
    for a, b in zip(jax.grad(loss(lean_attention), argnums=(0, 1, 2))(q, k, v), g_ref):
        np.testing.assert_allclose(a, b, atol=1e-4)
    half = [t.astype(jnp.bfloat16) for t in (q, k, v)]
    out = lean_attention(*half)
    assert out.dtype == jnp.bfloat16 and float(jnp.abs(out.astype(jnp.float32) - ref).max()) < 0.05
    for a, b in zip(jax.grad(loss(lean_attention), argnums=(0, 1, 2))(*half), g_ref):
        assert a.dtype == jnp.bfloat16
        assert float(jnp.abs(a.astype(jnp.float32) - b).max()) < 0.05 * float(jnp.abs(b).max())


def test_encoder_attention_backends_agree(setup, monkeypatch):
    """DM_JAX_ATTENTION=pallas / lean reaches the encoder (read at trace time) and changes nothing."""
    model, params = setup
    b = make_batch(5, b=1)
    enc = lambda: model.apply({"params": params}, b["image"], b["state"], method=DualMind.encode_obs)
    ref = enc()
    for backend in ("pallas", "lean"):
        monkeypatch.setenv("DM_JAX_ATTENTION", backend)
        out = enc()
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=2e-5, rtol=1e-4)
    monkeypatch.setenv("DM_JAX_ATTENTION", "flash")
    with pytest.raises(ValueError, match="DM_JAX_ATTENTION"):
        enc()


def test_tanh_gelu_option_is_close_to_exact_and_validated(setup):
    """encoder.gelu="tanh" (a speed option) changes the tokens only slightly, keeps the
    parameters, and an unknown value is a config error; older configs load as exact."""
    model, params = setup
    cfg = CFG.replace(encoder={"gelu": "tanh"})
    b = make_batch(6, b=1)
    enc = lambda m: m.apply({"params": params}, b["image"], b["state"], method=DualMind.encode_obs)
    exact, tanh = np.asarray(enc(model)), np.asarray(enc(DualMind(cfg)))
    assert 0 < np.abs(exact - tanh).max() < 5e-2
    with pytest.raises(ValueError, match="gelu"):
        CFG.replace(encoder={"gelu": "relu"})
    d = CFG.to_dict()
    del d["encoder"]["gelu"]
    assert type(CFG).from_dict(d).encoder.gelu == "exact"
