"""Weight conversion from PyTorch ViT layouts (timm, MultiMAE) against a PyTorch reference
written here with random weights: our encoder must reproduce its patch tokens."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn

from dm_jax import weights  # noqa: E402
from dm_jax.config import EncoderConfig  # noqa: E402
from dm_jax.vit import IMAGENET_MEAN, IMAGENET_STD, ViTEncoder, sincos_2d  # noqa: E402

CFG = EncoderConfig(image_size=32, patch_size=8, width=64, depth=2, heads=4)


class RefAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads, self.qkv, self.proj = heads, nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = (q @ k.transpose(-2, -1) * (c // self.heads) ** -0.5).softmax(-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class RefMlp(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x):
        return self.fc2(nn.functional.gelu(self.fc1(x)))


class RefBlock(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim, eps=1e-6), nn.LayerNorm(dim, eps=1e-6)
        self.attn, self.mlp = RefAttention(dim, heads), RefMlp(dim)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class RefTimmViT(nn.Module):
    """timm VisionTransformer's layout: cls token first, learned pos_embed, blocks, norm, head."""

    def __init__(self, cfg, grid=None):
        super().__init__()
        g = grid or cfg.grid
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, cfg.width, cfg.patch_size, cfg.patch_size)
        self.cls_token = nn.Parameter(torch.randn(1, 1, cfg.width) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + g * g, cfg.width) * 0.02)
        self.blocks = nn.ModuleList(RefBlock(cfg.width, cfg.heads) for _ in range(cfg.depth))
        self.norm, self.head = nn.LayerNorm(cfg.width, eps=1e-6), nn.Linear(cfg.width, 10)

    def forward(self, x):
        x = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return x[:, 1:], x[:, 0]


class RefMultiMAE(nn.Module):
    """MultiMAE's layout: RGB input adapter with a sin-cos pos_emb buffer, global tokens
    appended after the patches, encoder blocks; a depth adapter that must be ignored."""

    def __init__(self, cfg):
        super().__init__()
        self.input_adapters = nn.ModuleDict({"rgb": nn.Module(), "depth": nn.Module()})
        rgb = self.input_adapters["rgb"]
        rgb.proj = nn.Conv2d(3, cfg.width, cfg.patch_size, cfg.patch_size)
        pe = torch.randn(1, cfg.width, cfg.grid, cfg.grid) * 0.02
        rgb.register_buffer("pos_emb", pe)
        self.input_adapters["depth"].proj = nn.Conv2d(1, cfg.width, cfg.patch_size, cfg.patch_size)
        self.global_tokens = nn.Parameter(torch.randn(1, 1, cfg.width) * 0.02)
        self.encoder = nn.ModuleList(RefBlock(cfg.width, cfg.heads) for _ in range(cfg.depth))

    def forward(self, x):
        rgb = self.input_adapters["rgb"]
        x = rgb.proj(x).flatten(2).transpose(1, 2) + rgb.pos_emb.flatten(2).transpose(1, 2)
        x = torch.cat([x, self.global_tokens.expand(x.shape[0], -1, -1)], 1)
        for blk in self.encoder:
            x = blk(x)
        return x[:, :-1], x[:, -1]


def images(n=3, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, CFG.image_size, CFG.image_size, 3), dtype=np.uint8)


def torch_input(frames):
    x = (frames.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(x.transpose(0, 3, 1, 2).copy())


def ours(params, frames):
    return np.asarray(ViTEncoder(CFG).apply({"params": params}, jnp.asarray(frames)))


@pytest.mark.parametrize("ref_cls,convert", [(RefTimmViT, weights.from_timm), (RefMultiMAE, weights.from_multimae)])
def test_converted_encoder_matches_pytorch(ref_cls, convert):
    torch.manual_seed(0)
    ref = ref_cls(CFG).eval()
    frames = images()
    with torch.no_grad():
        patches, glob = (t.numpy() for t in ref(torch_input(frames)))
    params = convert(ref.state_dict(), CFG)
    out = ours(params, frames)
    assert out.shape == (3, CFG.num_patches + 1, CFG.width)
    assert np.abs(out[:, :-1] - patches).max() <= 1e-4
    assert np.abs(out[:, -1] - glob).max() <= 1e-4
    assert weights.detect_layout(ref.state_dict()) == ("timm" if ref_cls is RefTimmViT else "multimae")


def test_load_encoder_into_model_from_files(tmp_path):
    from dm_jax.config import get_config
    from dm_jax.model import init_params

    cfg = get_config("tiny", encoder=dict(image_size=32, patch_size=8, width=64, depth=2, heads=4))
    params = init_params(cfg, jax.random.PRNGKey(0))
    torch.manual_seed(1)
    ref = RefMultiMAE(CFG).eval()
    path = tmp_path / "multimae.pth"
    torch.save({"model": ref.state_dict()}, path)
    new = weights.load_encoder_into(params, str(path), cfg.encoder)
    np.testing.assert_allclose(
        new["image_encoder"]["blocks_1"]["fc2"]["kernel"], ref.encoder[1].mlp.fc2.weight.detach().numpy().T
    )
    assert new["trunk"] is params["trunk"]
    np.savez(tmp_path / "w.npz", **{k: v.numpy() for k, v in ref.state_dict().items()})
    assert weights.load_state_dict(str(tmp_path / "w.npz")).keys() == ref.state_dict().keys()


def test_position_table_is_resized_to_other_grids():
    torch.manual_seed(2)
    ref = RefTimmViT(CFG, grid=CFG.grid)
    big = EncoderConfig(image_size=48, patch_size=8, width=64, depth=2, heads=4)  # grid 6 from 4
    params = weights.from_timm(ref.state_dict(), big)
    assert params["pos_embed"].shape == (1, 36, 64)
    smooth = sincos_2d(4, 64)
    up = weights.resize_pos_embed(smooth, 8)
    assert up.shape == (64, 64)
    # Corners keep their values roughly (bicubic with half-pixel centres).
    assert np.abs(up.reshape(8, 8, 64)[0, 0] - smooth.reshape(4, 4, 64)[0, 0]).max() < 0.35


def test_bad_checkpoints_get_clear_errors(tmp_path):
    torch.manual_seed(0)
    sd = RefTimmViT(CFG).state_dict()
    with pytest.raises(weights.WeightError, match="width 64, the encoder config has width 128"):
        weights.from_timm(sd, EncoderConfig(image_size=32, patch_size=8, width=128, depth=2, heads=4))
    with pytest.raises(weights.WeightError, match="more than the config's 1 blocks"):
        weights.from_timm(sd, EncoderConfig(image_size=32, patch_size=8, width=64, depth=1, heads=4))
    with pytest.raises(weights.WeightError, match="unrecognised"):
        weights.detect_layout({"foo.weight": np.zeros(3)})
    with pytest.raises(weights.WeightError, match="does not exist"):
        weights.load_state_dict(str(tmp_path / "nope.pth"))
    (tmp_path / "bad.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(weights.WeightError, match="bad.pth"):
        weights.load_state_dict(str(tmp_path / "bad.pth"))
