"""psljax.clip against open_clip torch: converted towers give the same embeddings.

Random-weight models only (no hub): tiny custom configs covering the config options, and the real
RN50 and ViT-B/32 architectures. BatchNorm affines and layer scales are randomised in torch and
BatchNorm statistics measured on images first, so that folding and every branch are exercised
(open_clip's init zeroes bn3, which would hide the bottleneck's main path).
"""
import dataclasses
import json

import chex
from flax.errors import ScopeParamShapeError
import jax
import jax.numpy as jnp
import numpy as np
import open_clip
import pytest
import torch
import torchvision.transforms.functional as TF

from psljax.clip import (CLIP_LOADERS, bundle_from_torch, clip_config, convert_state_dict, encode_image, encode_text,
                         load_clip, preprocess, register_clip_loader, tokenize)

TEXTS = ["a chair", "a red sofa next to the window in the living room", "toilet"]
TINY_RN = {"embed_dim": 32, "vision_cfg": {"layers": [1, 2, 1, 1], "width": 16, "head_width": 16, "image_size": 64},
           "text_cfg": {"context_length": 16, "width": 64, "heads": 4, "layers": 2}}
TINY_VIT = {"embed_dim": 48, "quick_gelu": True,
            "vision_cfg": {"layers": 2, "width": 64, "head_width": 16, "patch_size": 16, "image_size": 64,
                           "ls_init_value": 0.5},
            "text_cfg": {"context_length": 16, "width": 64, "heads": 4, "layers": 2, "ls_init_value": 0.5}}
# Other options: avg pooling, LN after pooling, no ln_pre, tanh GELU, custom eps, EOS pooling,
# a biased Linear text projection and the CustomTextCLIP layout ('text.' keys).
TINY_VIT_ALT = {"embed_dim": 40, "custom_text": True,
                "vision_cfg": {"layers": 1, "width": 64, "head_width": 32, "patch_size": 8, "image_size": 32,
                               "pool_type": "avg", "final_ln_after_pool": True, "no_ln_pre": True,
                               "act_kwargs": {"approximate": "tanh"}, "norm_kwargs": {"eps": 1e-6}},
                "text_cfg": {"context_length": 16, "width": 64, "heads": 2, "layers": 1, "pool_type": "eos",
                             "eos_id": 49407, "proj_bias": True}}


def _images(n, size, seed=0):
    """Smooth coloured gratings in [0, 1], (n, size, size, 3): unlike i.i.d. noise, their content
    survives a deep random network, so embeddings of different images differ."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    freq, phase, colour = rng.uniform(1, 4, (n, 2)), rng.uniform(0, 2 * np.pi, (n, 3)), rng.uniform(0, 1, (n, 3))
    wave = np.sin(2 * np.pi * (freq[:, 0, None, None] * xx + freq[:, 1, None, None] * yy))[..., None]
    return (colour[:, None, None] * (0.5 + 0.5 * np.sin(np.arcsin(wave) + phase[:, None, None]))).astype(np.float32)


def _randomise(model, seed=1):
    """Random BatchNorm affines and layer scales (open_clip zeroes bn3), then BatchNorm running
    statistics measured on images in train mode, so that activations stay O(1) through the depth
    and embeddings depend on the image (with default statistics a random ResNet is near constant)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(".gamma") or (name.startswith("visual.") and "bn" in name and name.endswith("weight")):
                p.copy_(0.5 + 0.5 * torch.rand(p.shape, generator=g))
            elif name.startswith("visual.") and ("bn" in name or "downsample.1" in name) and name.endswith("bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
        bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        if bns:
            for bn in bns:
                bn.reset_running_stats()
                bn.momentum = None  # cumulative average over the calibration pass
            size = model.visual.image_size
            model.visual.train()(torch.from_numpy(_images(8, size, seed=100 + seed)).permute(0, 3, 1, 2))
    return model.eval()


def _tiny(config, seed=0):
    torch.manual_seed(seed)
    cls = open_clip.CustomTextCLIP if config.get("custom_text") else open_clip.CLIP
    kwargs = {k: v for k, v in config.items() if k != "custom_text"}
    model = _randomise(cls(**kwargs))
    return model, bundle_from_torch(model, config, "tiny/random")


def _torch_image(model, bundle, images):
    """open_clip on the same normalised input (NCHW)."""
    x = np.asarray(preprocess(jnp.asarray(images), bundle.image_size, bundle.mean, bundle.std))
    with torch.no_grad():
        return model.encode_image(torch.from_numpy(x.copy()).permute(0, 3, 1, 2)).numpy()


def _torch_text(model, tokens):
    with torch.no_grad():
        return model.encode_text(torch.from_numpy(tokens).long()).numpy()


def _encode_image(bundle, images):
    return np.asarray(jax.jit(lambda p, x: encode_image(bundle, p, x))(bundle.params["image"], images))


def _encode_text(bundle, tokens):
    return np.asarray(jax.jit(lambda p, t: encode_text(bundle, p, t))(bundle.params["text"], tokens))


def _rel(a, b):
    return np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)


def _assert_parity(ours, ref, tol=1e-4):
    chex.assert_equal_shape([ours, ref])
    chex.assert_type(ours, np.float32)
    assert _rel(ours, ref).max() <= tol, _rel(ours, ref)
    # not degenerate: different inputs give clearly different, non-zero embeddings
    assert np.linalg.norm(ref, axis=-1).min() > 1e-3
    assert _rel(ref[0], ref[1]) > 1e-2


@pytest.fixture(scope="module", params=["rn", "vit", "vit_alt"])
def tiny(request):
    return _tiny({"rn": TINY_RN, "vit": TINY_VIT, "vit_alt": TINY_VIT_ALT}[request.param])


@pytest.fixture(scope="module")
def rn50():
    torch.manual_seed(0)
    model = _randomise(open_clip.create_model("RN50"))
    return model, bundle_from_torch(model, open_clip.get_model_config("RN50"), "RN50/randomised", tokenizer_name="RN50")


@pytest.fixture(scope="module")
def vit_b32():
    torch.manual_seed(0)
    model = open_clip.create_model("ViT-B-32").eval()
    return model, bundle_from_torch(model, open_clip.get_model_config("ViT-B-32"), "ViT-B-32/random",
                                    tokenizer_name="ViT-B-32")


def test_tiny_towers_match_open_clip(tiny):
    model, bundle = tiny
    images = _images(3, bundle.image_size)
    ours = _encode_image(bundle, images)
    _assert_parity(ours, _torch_image(model, bundle, images))
    tokens = tokenize(TEXTS, bundle)
    ours = _encode_text(bundle, tokens)
    _assert_parity(ours, _torch_text(model, tokens))
    assert np.isclose(float(bundle.params["logit_scale"]), float(model.logit_scale.detach()))


@pytest.mark.parametrize("arch", ["rn50", "vit_b32"])
def test_real_architectures_match_open_clip(arch, request):
    model, bundle = request.getfixturevalue(arch)
    assert bundle.image_size == 224 and bundle.embed_dim == {"rn50": 1024, "vit_b32": 512}[arch]
    images = _images(2, 224)
    ours = _encode_image(bundle, images)
    _assert_parity(ours, _torch_image(model, bundle, images))
    tokens = tokenize(TEXTS[:2], bundle)
    ours = _encode_text(bundle, tokens)
    _assert_parity(ours, _torch_text(model, tokens))


def _bf16_close_to_f32(bundle, images):
    bf16 = dataclasses.replace(bundle, image_module=bundle.image_module.clone(dtype=jnp.bfloat16))
    ref = _encode_image(bundle, images)
    ours = _encode_image(bf16, images)
    chex.assert_type(ours, np.float32)
    cos = (ours * ref).sum(-1) / np.linalg.norm(ours, axis=-1) / np.linalg.norm(ref, axis=-1)
    assert cos.min() > 0.99, cos
    assert _rel(ours, ref).max() > 1e-5  # really ran in bfloat16


def test_bfloat16_activations_close_to_float32_rn50(rn50):
    _bf16_close_to_f32(rn50[1], _images(2, 224, seed=3))


def test_bfloat16_activations_close_to_float32_tiny(tiny):
    _bf16_close_to_f32(tiny[1], _images(2, tiny[1].image_size, seed=3))


@pytest.fixture(scope="module")
def tiny_rn_name(tmp_path_factory):
    """TINY_RN registered as an open_clip model config, so that load_clip can build it by name."""
    config_file = tmp_path_factory.mktemp("configs") / "psljax-tiny-rn.json"
    config_file.write_text(json.dumps(TINY_RN))
    open_clip.add_model_config(config_file)
    return "psljax-tiny-rn"


def test_load_clip_random_weights_equal_seeded_open_clip(tiny_rn_name):
    bundle = load_clip(tiny_rn_name, seed=2)
    torch.manual_seed(2)
    ref = convert_state_dict(open_clip.create_model(tiny_rn_name).state_dict(), TINY_RN)
    assert jax.tree.structure(bundle.params) == jax.tree.structure(ref)
    assert all(np.array_equal(np.asarray(a), b) for a, b in zip(jax.tree.leaves(bundle.params), jax.tree.leaves(ref)))
    assert bundle.model_id == f"{tiny_rn_name}/random-seed2" and bundle.context_length == 16
    other = load_clip(tiny_rn_name, seed=3)
    assert not np.array_equal(np.asarray(other.params["image"]["attnpool"]["c_proj"]["kernel"]),
                              np.asarray(bundle.params["image"]["attnpool"]["c_proj"]["kernel"]))


def test_load_clip_from_checkpoint_file(tiny_rn_name, tmp_path):
    torch.manual_seed(5)
    model = _randomise(open_clip.create_model(tiny_rn_name))
    torch.save(model.state_dict(), tmp_path / "open_clip_pytorch_model.bin")
    bundle = load_clip(tiny_rn_name, pretrained=str(tmp_path / "open_clip_pytorch_model.bin"))
    assert bundle.model_id.startswith(f"{tiny_rn_name}/file-") and len(bundle.model_id.split("file-")[1]) == 12
    images = _images(2, 64, seed=4)
    _assert_parity(_encode_image(bundle, images),
                   _torch_image(model, bundle, images))


def test_preprocess_matches_torchvision_resize_and_normalise():
    mean, std = open_clip.OPENAI_DATASET_MEAN, open_clip.OPENAI_DATASET_STD
    cubic, linear = TF.InterpolationMode.BICUBIC, TF.InterpolationMode.BILINEAR
    for size, method, mode in [(256, "bicubic", cubic), (96, "bicubic", cubic), (48, "bicubic", cubic),
                               (160, "bilinear", linear), (40, "bilinear", linear)]:
        images = _images(2, size, seed=size)
        ours = np.asarray(preprocess(jnp.asarray(images), 64, mean, std, method))
        x = TF.resize(torch.from_numpy(images).permute(0, 3, 1, 2), [64, 64], interpolation=mode, antialias=True)
        ref = TF.normalize(x, mean, std).permute(0, 2, 3, 1).numpy()
        chex.assert_shape(ours, (2, 64, 64, 3))
        np.testing.assert_allclose(ours, ref, atol=5e-5, err_msg=f"{size} px {method}")
    same = _images(1, 64)
    np.testing.assert_allclose(np.asarray(preprocess(jnp.asarray(same), 64, mean, std)),
                               (same - np.array(mean)) / np.array(std), atol=1e-6)


def test_tokenize_equals_open_clip():
    ours = tokenize(TEXTS)
    ref = open_clip.get_tokenizer("RN50")(TEXTS).numpy()
    chex.assert_type(ours, np.int32)
    chex.assert_shape(ours, (3, 77))
    np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(tokenize("a chair"), ref[:1])


def test_text_cut_after_eot_gives_same_embedding(tiny):
    _, bundle = tiny
    tokens = tokenize(TEXTS, bundle)
    full = _encode_text(bundle, tokens)
    cut = tokens[:, :int(np.argmax(tokens, axis=-1).max()) + 1]
    assert bundle.text_module.pool_type in ("argmax", "eos") and cut.shape[1] < tokens.shape[1]
    np.testing.assert_allclose(_encode_text(bundle, cut), full,
                               rtol=1e-5, atol=1e-6)


def test_bad_inputs_raise_clear_errors():
    _, bundle = _tiny(TINY_RN)
    p = bundle.params
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        encode_image(bundle, p["image"], jnp.zeros((64, 64, 3)))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        encode_image(bundle, p["image"], jnp.zeros((1, 64, 64, 4)))
    with pytest.raises(ValueError, match="floats in \\[0, 1\\], got uint8"):
        encode_image(bundle, p["image"], jnp.zeros((1, 64, 64, 3), jnp.uint8))
    with pytest.raises(ValueError, match="square"):
        encode_image(bundle, p["image"], jnp.zeros((1, 48, 64, 3)))
    with pytest.raises(ValueError, match="exceed the context length 16"):
        encode_text(bundle, p["text"], jnp.zeros((1, 17), jnp.int32))
    with pytest.raises(ValueError, match="integers"):
        encode_text(bundle, p["text"], jnp.zeros((1, 8)))
    with pytest.raises(TypeError, match="image tower"):
        encode_image(bundle.text_module, p["text"], jnp.zeros((1, 64, 64, 3)))
    with pytest.raises(TypeError, match=r"bundle.params\['image'\]"):
        encode_image(bundle, p, jnp.zeros((1, 64, 64, 3)))
    _, vit = _tiny(TINY_VIT)  # embed_dim 48 vs 32: Flax names the parameter and both shapes
    with pytest.raises(ScopeParamShapeError, match=r"text_projection.*\(64, 32\).*\(64, 48\)"):
        encode_text(bundle, vit.params["text"], jnp.zeros((1, 16), jnp.int32))
    torch.manual_seed(0)
    vit_sd = open_clip.CLIP(**TINY_VIT).state_dict()
    with pytest.raises(KeyError, match="visual.conv1.weight|visual.bn1"):
        convert_state_dict(vit_sd, TINY_RN)
    wider = {**TINY_RN, "embed_dim": 64}
    with pytest.raises(ValueError, match="attnpool.*shape|c_proj.*shape|text_projection.*shape"):
        convert_state_dict(_tiny(TINY_RN)[0].state_dict(), wider)
    with pytest.raises(ValueError, match="timm_model_name"):
        clip_config({**TINY_VIT, "vision_cfg": {**TINY_VIT["vision_cfg"], "timm_model_name": "vit_base"}})
    with pytest.raises(ValueError, match="unknown CLIP model"):
        load_clip("no-such-model")
    with pytest.raises(FileNotFoundError, match="pretrained='/path/to/open_clip_pytorch_model.bin'.*HF_HOME"):
        load_clip("RN50", pretrained="/nonexistent/weights.bin")


def test_offline_pretrained_tag_says_how_to_supply_weights():
    """conftest sets HF_HUB_OFFLINE=1; these machines hold no hub weights."""
    with pytest.raises(ConnectionError, match="RN50/openai.*pretrained='/path/to/open_clip_pytorch_model.bin'.*HF_HOME"):
        load_clip("RN50", pretrained="openai")


def test_openai_tags_switch_on_quick_gelu():
    from psljax.clip.load import _resolve_weights

    for name in ("RN50", "ViT-B-32"):
        config = open_clip.get_model_config(name)
        assert not config.get("quick_gelu", False)
        assert _resolve_weights(name, config, "openai", 0) == (True, f"{name}/openai")
        assert _resolve_weights(name, config, None, 4) == (False, f"{name}/random-seed4")
    assert _resolve_weights("ViT-B-32", open_clip.get_model_config("ViT-B-32"), "laion2b_s34b_b79k", 0)[0] is False


def test_registered_loader_serves_its_name():
    _, bundle = _tiny(TINY_RN)
    register_clip_loader("psljax-test/tiny", lambda pretrained, seed, dtype: bundle)
    try:
        assert load_clip("psljax-test/tiny") is bundle
    finally:
        del CLIP_LOADERS["psljax-test/tiny"]
