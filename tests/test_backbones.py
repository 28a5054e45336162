import argparse
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from lit_safety.backbones import MissingWeights, Preprocess, create_backbone
from lit_safety.backbones.autoencoder import pretrain
from lit_safety.backbones.vit import VC1, timm_vit_to_hf, vc1_config

D, DEPTH, HEADS, PATCH, SIZE = 32, 2, 4, 8, 32


def timm_layout_state(seed=0):
    """Random weights under the timm/MAE ViT key names and shapes, plus MAE decoder keys."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g) * 0.2  # noqa: E731
    n = (SIZE // PATCH) ** 2 + 1
    sd = {
        "cls_token": r(1, 1, D),
        "pos_embed": r(1, n, D),
        "patch_embed.proj.weight": r(D, 3, PATCH, PATCH),
        "patch_embed.proj.bias": r(D),
        "norm.weight": 1 + r(D),
        "norm.bias": r(D),
        "mask_token": r(1, 1, D),
        "decoder_embed.weight": r(16, D),
    }
    for i in range(DEPTH):
        b = f"blocks.{i}."
        sd |= {
            b + "norm1.weight": 1 + r(D),
            b + "norm1.bias": r(D),
            b + "attn.qkv.weight": r(3 * D, D),
            b + "attn.qkv.bias": r(3 * D),
            b + "attn.proj.weight": r(D, D),
            b + "attn.proj.bias": r(D),
            b + "norm2.weight": 1 + r(D),
            b + "norm2.bias": r(D),
            b + "mlp.fc1.weight": r(4 * D, D),
            b + "mlp.fc1.bias": r(4 * D),
            b + "mlp.fc2.weight": r(D, 4 * D),
            b + "mlp.fc2.bias": r(D),
        }
    return sd


def plain_vit_cls(sd, x, eps=1e-6):
    """An independent ViT forward over the timm weights: CLS after the final LayerNorm."""
    b = x.shape[0]
    t = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=PATCH)
    t = (
        torch.cat([sd["cls_token"].expand(b, -1, -1), t.flatten(2).transpose(1, 2)], 1)
        + sd["pos_embed"]
    )
    n, dh = t.shape[1], D // HEADS
    for i in range(DEPTH):
        p = lambda k, i=i: sd[f"blocks.{i}.{k}"]  # noqa: E731
        h = F.layer_norm(t, (D,), p("norm1.weight"), p("norm1.bias"), eps)
        q, k, v = (
            F.linear(h, p("attn.qkv.weight"), p("attn.qkv.bias"))
            .view(b, n, 3, HEADS, dh)
            .permute(2, 0, 3, 1, 4)
        )
        a = ((q @ k.transpose(-1, -2)) / math.sqrt(dh)).softmax(-1) @ v
        t = t + F.linear(
            a.transpose(1, 2).reshape(b, n, D), p("attn.proj.weight"), p("attn.proj.bias")
        )
        h = F.layer_norm(t, (D,), p("norm2.weight"), p("norm2.bias"), eps)
        t = t + F.linear(
            F.gelu(F.linear(h, p("mlp.fc1.weight"), p("mlp.fc1.bias"))),
            p("mlp.fc2.weight"),
            p("mlp.fc2.bias"),
        )
    return F.layer_norm(t, (D,), sd["norm.weight"], sd["norm.bias"], eps)[:, 0]


def tiny_vc1_config():
    return vc1_config(
        image_size=SIZE,
        patch_size=PATCH,
        hidden_size=D,
        num_hidden_layers=DEPTH,
        num_attention_heads=HEADS,
        intermediate_size=4 * D,
    )


def test_timm_key_conversion_drops_decoder_and_splits_qkv():
    sd = timm_layout_state()
    hf = timm_vit_to_hf(sd)
    assert not any("decoder" in k or "mask_token" in k for k in hf)
    q = hf["layers.1.attention.q_proj.weight"]
    v = hf["layers.1.attention.v_proj.weight"]
    torch.testing.assert_close(q, sd["blocks.1.attn.qkv.weight"][:D])
    torch.testing.assert_close(v, sd["blocks.1.attn.qkv.weight"][2 * D :])
    legacy = timm_vit_to_hf(sd, legacy=True)
    assert "encoder.layer.1.attention.attention.query.weight" in legacy
    assert "encoder.layer.0.output.dense.weight" in legacy and len(legacy) == len(hf)


def test_vc1_checkpoint_loads_and_matches_plain_torch(tmp_path):
    sd = timm_layout_state()
    path = tmp_path / "vc1_tiny.pth"
    torch.save({"model": sd}, path)
    model = VC1(weights=str(path), config=tiny_vc1_config()).freeze()
    x = torch.randn(3, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(model(x), plain_vit_cls(sd, x), atol=1e-5, rtol=1e-4)
    assert model.describe()["preprocessing"]["mean"] == (0.485, 0.456, 0.406)


def test_vc1_checkpoint_with_objects_is_refused(tmp_path):
    path = tmp_path / "vc1_pickled.pth"
    torch.save({"model": timm_layout_state(), "args": argparse.Namespace(lr=1)}, path)
    with pytest.raises(ValueError, match="holds more than tensors"):
        VC1(weights=str(path), config=tiny_vc1_config())


def test_backbones_without_weights_say_how_to_get_them(tmp_path):
    with pytest.raises(MissingWeights, match="vc1_vitb.pth"):
        create_backbone("vc1-vitb")
    with pytest.raises(MissingWeights, match="pretrain-backbone"):
        create_backbone("ae-conv")
    with pytest.raises(MissingWeights, match="huggingface-cli download"):
        create_backbone("clip-vit-b32", weights=str(tmp_path / "nowhere"))


def test_clip_tower_embeds_mean_of_tokens():
    from transformers import CLIPVisionConfig

    cfg = CLIPVisionConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        image_size=32,
        patch_size=8,
    )
    model = create_backbone("clip-vit-b32", config=cfg)
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        tokens = model.model(pixel_values=x).last_hidden_state
        torch.testing.assert_close(model(x), tokens.mean(1))
    assert model.embed_dim == 32 and model.preprocess.size == 32


def test_random_vit_is_seeded():
    a, b = create_backbone("random-vit"), create_backbone("random-vit")
    assert a.weights_hash() == b.weights_hash()
    assert create_backbone("random-vit", seed=1).weights_hash() != a.weights_hash()


@pytest.mark.slow  # 22 s of learning; `make test-all` runs it
def test_autoencoder_pretraining_reduces_error_and_loads(tmp_path):
    g = torch.Generator().manual_seed(0)
    # images with structure an autoencoder can learn: smooth random blobs
    images = F.interpolate(torch.rand(64, 3, 4, 4, generator=g), size=64, mode="bilinear") * 2 - 1
    path = pretrain(images, tmp_path / "ae.safetensors", epochs=40, batch_size=16, progress=False)
    cfg = __import__("json").loads(path.with_suffix(".json").read_text())
    baseline = images.var().item()  # error of predicting the mean image
    assert cfg["final_mse"] < 0.5 * baseline
    model = create_backbone("ae-conv", weights=str(path))
    assert model(images[:2]).shape == (2, 256)
    assert model.weights_hash() == create_backbone("ae-conv", weights=str(path)).weights_hash()


def test_pretraining_with_targets_regresses_each_frames_objects_from_its_cameras(tmp_path):
    """Known answer: a bright bar in camera 0 of each frame sits at the target's position, camera 1
    is noise. The head sees a frame's two latents together, so it can learn the position only if
    the batches keep each frame's cameras side by side, in order (shuffled targets: 0.94 of the
    variance left, against 0.12 here)."""
    g = torch.Generator().manual_seed(0)
    frames = 32
    where = torch.rand(frames, generator=g)
    images = torch.rand(frames, 2, 3, 64, 64, generator=g) * 0.2 - 1
    for i, w in enumerate(where):
        col = int(w * 56)
        images[i, 0, :, :, col : col + 8] = 1.0
    targets = where[:, None] * 2 - 1
    path = pretrain(
        images.flatten(0, 1),
        tmp_path / "ae.safetensors",
        epochs=12,
        batch_size=16,
        progress=False,
        targets=targets,
    )
    cfg = __import__("json").loads(path.with_suffix(".json").read_text())
    assert cfg["objects_weight"] == 1.0
    assert cfg["final_objects_mse"] < 0.25 * targets.var().item()
    assert create_backbone("ae-conv", weights=str(path))(images[0]).shape == (2, 256)
    with pytest.raises(ValueError, match="whole number of cameras"):
        pretrain(images.flatten(0, 1)[:-1], tmp_path / "x.safetensors", epochs=1, targets=targets)


def test_preprocess_resizes_crops_and_normalises():
    img = Image.fromarray(np.full((90, 160, 3), 255, dtype=np.uint8))
    x = Preprocess(32, (0.5, 0.5, 0.5), (0.25, 0.25, 0.25))(img)
    assert x.shape == (3, 32, 32)
    torch.testing.assert_close(x, torch.full_like(x, 2.0))
