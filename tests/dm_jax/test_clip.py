"""CLIP in Flax against a PyTorch reference of the OpenAI CLIP layout (random weights), the
converter's file formats and errors, and the clean-room BPE tokenizer against open_clip's."""

import importlib.util
import os
from collections import OrderedDict

import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn

from dm_jax.prompts import bpe, clip  # noqa: E402
from dm_jax.weights import WeightError  # noqa: E402

TINY = clip.CLIPConfig(
    embed_dim=24,
    image_size=32,
    patch_size=8,
    vision_width=32,
    vision_layers=2,
    vision_heads=2,
    context=77,
    vocab_size=49408,
    text_width=32,
    text_heads=2,
    text_layers=2,
)


# ------------------------------------------------------------------ PyTorch reference (OpenAI layout)
class QuickGELU(nn.Module):
    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class RefBlock(nn.Module):
    def __init__(self, w, heads, act):
        super().__init__()
        self.attn = nn.MultiheadAttention(w, heads)
        self.ln_1, self.ln_2 = nn.LayerNorm(w), nn.LayerNorm(w)
        self.mlp = nn.Sequential(OrderedDict(c_fc=nn.Linear(w, 4 * w), gelu=act(), c_proj=nn.Linear(4 * w, w)))

    def forward(self, x, mask=None):  # [L, N, W], sequence first as in OpenAI's code
        h = self.ln_1(x)
        x = x + self.attn(h, h, h, need_weights=False, attn_mask=mask)[0]
        return x + self.mlp(self.ln_2(x))


class RefTransformer(nn.Module):
    def __init__(self, w, layers, heads, act):
        super().__init__()
        self.resblocks = nn.ModuleList(RefBlock(w, heads, act) for _ in range(layers))

    def forward(self, x, mask=None):
        for b in self.resblocks:
            x = b(x, mask)
        return x


class RefVisual(nn.Module):
    def __init__(self, c, act):
        super().__init__()
        w = c.vision_width
        self.conv1 = nn.Conv2d(3, w, c.patch_size, c.patch_size, bias=False)
        self.class_embedding = nn.Parameter(torch.randn(w))
        self.positional_embedding = nn.Parameter(torch.randn(c.grid**2 + 1, w))
        self.ln_pre, self.ln_post = nn.LayerNorm(w), nn.LayerNorm(w)
        self.transformer = RefTransformer(w, c.vision_layers, c.vision_heads, act)
        self.proj = nn.Parameter(torch.randn(w, c.embed_dim))

    def forward(self, x):  # [N, 3, S, S]
        x = self.conv1(x).flatten(2).permute(0, 2, 1)
        x = torch.cat([self.class_embedding.expand(x.shape[0], 1, -1), x], 1) + self.positional_embedding
        x = self.transformer(self.ln_pre(x).permute(1, 0, 2)).permute(1, 0, 2)
        x = self.ln_post(x)
        return x[:, 0] @ self.proj, x[:, 1:]


class RefCLIP(nn.Module):
    def __init__(self, c, act=QuickGELU):
        super().__init__()
        self.visual = RefVisual(c, act)
        self.token_embedding = nn.Embedding(c.vocab_size, c.text_width)
        self.positional_embedding = nn.Parameter(torch.randn(c.context, c.text_width))
        self.transformer = RefTransformer(c.text_width, c.text_layers, c.text_heads, act)
        self.ln_final = nn.LayerNorm(c.text_width)
        self.text_projection = nn.Parameter(torch.randn(c.text_width, c.embed_dim))
        self.logit_scale = nn.Parameter(torch.tensor(4.6))
        self.context = c.context

    def encode_text(self, ids):
        x = self.token_embedding(ids) + self.positional_embedding
        mask = torch.full((self.context, self.context), float("-inf")).triu(1)
        x = self.transformer(x.permute(1, 0, 2), mask).permute(1, 0, 2)
        x = self.ln_final(x)
        return x[torch.arange(x.shape[0]), ids.argmax(-1)] @ self.text_projection, x

    def forward(self, images, ids):
        return self.visual(images), self.encode_text(ids)


def randomise(model, seed=0):
    """Every parameter random (LayerNorm scales around 1), so no layer is an identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith(("ln_1.weight", "ln_2.weight", "ln_pre.weight", "ln_post.weight", "ln_final.weight")):
                p.copy_(1.0 + 0.1 * r)
            elif "embedding" in name:
                p.copy_(0.1 * r)
            else:
                p.copy_(r / max(1.0, p.shape[-1] ** 0.5) if p.ndim > 1 else 0.02 * r)
    return model.eval()


def _torch_pixels(images, cfg):
    x = (images.astype(np.float32) / 255.0 - np.float32(clip.CLIP_MEAN)) / np.float32(clip.CLIP_STD)
    return torch.from_numpy(x).permute(0, 3, 1, 2)


def _ids(batch, cfg, seed=1):
    r = np.random.default_rng(seed)
    ids = np.zeros((batch, cfg.context), np.int64)
    for i, n in enumerate(r.integers(3, 20, batch)):
        ids[i, 0] = 49406
        ids[i, 1 : n - 1] = r.integers(1, 49405, n - 2)
        ids[i, n - 1] = 49407
    return ids


def check_parity(ref, cfg, sd, n_img=2, n_txt=3, tol=1e-4):
    got_cfg, params = clip.convert_clip(sd, cfg)
    assert got_cfg == cfg
    images = np.random.default_rng(0).integers(0, 256, (n_img, cfg.image_size, cfg.image_size, 3), np.uint8)
    ids = _ids(n_txt, cfg)
    with torch.no_grad():
        (vp, vt), (tp, tt) = ref(_torch_pixels(images, cfg), torch.from_numpy(ids))
    im = clip.encode_image(cfg, params["visual"], images)
    tx = clip.encode_text(cfg, params["text"], ids.astype(np.int32))
    errs = {
        "image_pooled": np.abs(np.asarray(im["pooled"]) - vp.numpy()).max(),
        "image_tokens": np.abs(np.asarray(im["tokens"]) - vt.numpy()).max(),
    }
    mask = np.asarray(tx["mask"])
    eot = ids.argmax(-1)
    assert mask.sum(1).tolist() == (eot + 1).tolist()
    errs["text_pooled"] = np.abs(np.asarray(tx["pooled"]) - tp.numpy()).max()
    errs["text_tokens"] = max(
        np.abs(np.asarray(tx["tokens"])[i, : eot[i] + 1] - tt.numpy()[i, : eot[i] + 1]).max() for i in range(n_txt)
    )
    assert np.asarray(im["tokens"]).shape == (n_img, cfg.grid**2, cfg.vision_width)
    assert np.asarray(tx["tokens"]).shape == (n_txt, cfg.context, cfg.text_width)
    print({k: float(v) for k, v in errs.items()})
    for k, v in errs.items():
        assert v <= tol, (k, v)
    return params


@pytest.mark.parametrize("act", ["quick_gelu", "gelu"])
def test_tiny_clip_matches_the_pytorch_reference(act):
    cfg = TINY if act == "quick_gelu" else clip.CLIPConfig(**{**TINY.__dict__, "act": "gelu"})
    ref = randomise(RefCLIP(cfg, QuickGELU if act == "quick_gelu" else nn.GELU))
    check_parity(ref, cfg, ref.state_dict())


def test_vit_b16_shapes_match_the_pytorch_reference():
    """ViT-B/16's real tensor shapes (random weights): 224x224 input, patch 16, width 768 /
    12 heads, text 512 / 8 heads, 77 tokens, 49408 vocabulary, 512-d embedding; two blocks
    per tower instead of twelve (every block has the same shapes; twelve take ~35 s here)."""
    cfg = clip.CLIPConfig(**{**clip.VIT_B_16.__dict__, "vision_layers": 2, "text_layers": 2})
    ref = randomise(RefCLIP(cfg), seed=3)
    sd = {k: v.numpy() for k, v in ref.state_dict().items()}
    check_parity(ref, cfg, sd, n_img=1, n_txt=2)


def test_checkpoint_files_and_errors(tmp_path):
    ref = randomise(RefCLIP(TINY), seed=5)
    sd = ref.state_dict()
    # open_clip training checkpoints: {"state_dict": {"module.<name>": ...}}, as .pt
    wrapped = {"epoch": 3, "state_dict": {f"module.{k}": v for k, v in sd.items()}}
    torch.save(wrapped, tmp_path / "epoch_3.pt")
    cfg, params = clip.load_clip(str(tmp_path / "epoch_3.pt"), cfg=TINY)
    assert cfg == TINY
    # safetensors
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "clip.safetensors"))
    cfg2, params2 = clip.load_clip(str(tmp_path / "clip.safetensors"), cfg=TINY)
    np.testing.assert_array_equal(params["text"]["text_projection"], params2["text"]["text_projection"])
    # OpenAI's releases are TorchScript archives.
    scripted = torch.jit.trace(ref, (torch.zeros(1, 3, 32, 32), torch.from_numpy(_ids(1, TINY))), check_trace=False)
    scripted.save(str(tmp_path / "ViT-tiny.pt"))
    assert clip._is_torchscript(str(tmp_path / "ViT-tiny.pt"))
    cfg3, params3 = clip.load_clip(str(tmp_path / "ViT-tiny.pt"), cfg=TINY)
    np.testing.assert_array_equal(params["visual"]["conv1"]["kernel"], params3["visual"]["conv1"]["kernel"])

    with pytest.raises(WeightError, match="does not exist"):
        clip.load_clip(str(tmp_path / "nope.pt"))
    with pytest.raises(WeightError, match="missing visual.conv1.weight"):
        clip.convert_clip({k: v for k, v in sd.items() if k != "visual.conv1.weight"}, TINY)
    with pytest.raises(WeightError, match="Hugging Face"):
        clip.convert_clip({"vision_model.embeddings.patch_embedding.weight": np.zeros((4, 3, 2, 2))})
    broken = {k: v for k, v in sd.items() if k != "transformer.resblocks.1.mlp.c_fc.bias"}
    with pytest.raises(WeightError, match="transformer.resblocks.1 is missing"):
        clip.convert_clip(broken, TINY)
    bad = dict(sd)
    bad["visual.proj"] = torch.zeros(TINY.vision_width + 1, TINY.embed_dim)
    with pytest.raises(WeightError, match="visual.*proj"):
        clip.convert_clip(bad, TINY)
    with pytest.raises(WeightError, match="vision_layers"):
        clip.convert_clip(sd, clip.CLIPConfig(**{**TINY.__dict__, "vision_layers": 3}))
    with pytest.raises(WeightError, match="act"):
        clip.CLIPConfig(act="relu")


# ------------------------------------------------------------------ tokenizer
TEXTS = [
    "a photo of a cat",
    "Pick up the PUCK and place it at the goal!",
    "  spaced \n\t out   ",
    "it's what we'd've done, isn't it?",
    "naïve café — 3.14159 costs $42",
    "reach-v3: push the button 12x",
    "emoji 🤖 and CJK 机器人",
    "&amp; html &lt;b&gt; entities",
    "",
    "x" * 300,
]


@pytest.fixture(scope="module")
def tok():
    try:
        return bpe.BPETokenizer()
    except bpe.TokenizerError as e:
        pytest.skip(str(e))


def _open_clip_tokenizer():
    """open_clip's own tokenizer module, loaded from its file: the package itself needs
    torchvision, which does not import beside our CPU torch build."""
    spec = importlib.util.find_spec("open_clip")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = os.path.join(list(spec.submodule_search_locations)[0], "tokenizer.py")
    try:
        s = importlib.util.spec_from_file_location("_open_clip_tokenizer_ref", path)
        mod = importlib.util.module_from_spec(s)
        s.loader.exec_module(mod)
        return mod.SimpleTokenizer()
    except Exception:
        return None


def test_tokenizer_hand_checked_ids_and_properties(tok):
    ids = tok(["a photo of a cat", "a dog"])
    assert ids.shape == (2, 77) and ids.dtype == np.int32
    assert ids[0, :7].tolist() == [49406, 320, 1125, 539, 320, 2368, 49407] and (ids[0, 7:] == 0).all()
    assert ids[1, :4].tolist() == [49406, 320, 1929, 49407]
    assert tok.vocab_size == 49408 and (tok.sot_id, tok.eot_id) == (49406, 49407)
    # Lower-casing and whitespace cleaning.
    assert tok.encode("A  PHOTO\tof\n a Cat ") == tok.encode("a photo of a cat")
    assert tok.decode(tok.encode("Pick up the puck")) == "pick up the puck"
    long = tok(["word " * 200])[0]
    assert long[0] == 49406 and long[-1] == 49407 and (long != 0).all()
    assert tok([""])[0, :3].tolist() == [49406, 49407, 0]
    with pytest.raises(bpe.TokenizerError, match="expected a string"):
        tok.encode(3)


def test_tokenizer_matches_open_clip(tok):
    ref = _open_clip_tokenizer()
    if ref is None:
        pytest.skip("open_clip's tokenizer module is not importable")
    texts = TEXTS + [line for line in _metaworld_like_texts()]
    got = tok(texts)
    want = ref(texts, context_length=77).numpy()
    for t, g, w in zip(texts, got, want):
        assert g.tolist() == w.tolist(), t


def test_vocab_file_errors(tmp_path, monkeypatch):
    monkeypatch.delenv("DM_CLIP_BPE_VOCAB", raising=False)
    monkeypatch.setattr(bpe.importlib.util, "find_spec", lambda *a, **k: None)  # no package ships it
    with pytest.raises(bpe.TokenizerError, match="not found.*missing.txt.gz.*open_clip_torch"):
        bpe.find_vocab(str(tmp_path / "missing.txt.gz"))
    bad = tmp_path / "bad.txt.gz"
    bad.write_bytes(b"not gzip")
    with pytest.raises(bpe.TokenizerError, match="not a gzip"):
        bpe.BPETokenizer(str(bad))
    import gzip

    short = tmp_path / "short.txt.gz"
    short.write_bytes(gzip.compress(b"#version\na b\n"))
    with pytest.raises(bpe.TokenizerError, match="truncated"):
        bpe.BPETokenizer(str(short))


def _metaworld_like_texts():
    return [
        "Open a drawer by its handle.",
        "Press a button from the top.",
        "Insert the peg into the hole's side!",
        "Sweep a puck off the table; don't miss.",
        "Rotate the faucet counter-clockwise (90°).",
    ]
