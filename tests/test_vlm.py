"""psljax.vlm: the shipped world VLM loads offline and recognises held-out houses; data labelling,
the contrastive loss, pretraining (smoke) and bad-input errors."""
import json
import os
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import psljax.vlm  # noqa: F401  registers psljax/world-small
from envs import episodes
from envs.scene import STRUCTURE, generate_house, house_seeds
from psljax.clip.load import CLIPBundle, encode_image, encode_text, load_clip, tokenize
from psljax.vlm import data as vdata
from psljax.vlm import model as vmodel
from psljax.vlm import pretrain as vpretrain
from psljax.vlm.report import modality_gap, zero_shot


@pytest.fixture(scope="module")
def shipped():
    return load_clip("psljax/world-small")


@pytest.fixture(scope="module")
def held_out():
    # Two fresh test-split houses (never seen in training); object views only.
    return vdata.make_dataset(house_seeds("test", 2, offset=500), 96, seed=7, random_views=False,
                              views_per_object=3, render_chunk=96)


def test_shipped_bundle_has_the_clip_interface(shipped):
    assert isinstance(shipped, CLIPBundle)
    card = vmodel.shipped_card()
    assert shipped.model_id == f"psljax/world-small/{card['sha256'][:12]}"
    assert shipped.image_size == 64 and shipped.embed_dim == card["config"]["embed_dim"]
    assert set(shipped.params) == {"image", "text", "logit_scale"}
    assert os.path.getsize(vmodel.SHIPPED_WEIGHTS) < 20 * 2 ** 20
    frames = jax.random.uniform(jax.random.key(0), (2, 64, 64, 3))
    z = encode_image(shipped, shipped.params["image"], frames)
    t = encode_text(shipped, shipped.params["text"], jnp.asarray(tokenize(["a chair", "a red sofa"], shipped)))
    chex.assert_shape([z, t], (2, shipped.embed_dim))
    assert bool(jnp.all(jnp.isfinite(z)))
    chex.assert_shape(tokenize("a chair", shipped), (1, shipped.context_length))


def test_shipped_model_recognises_categories_in_held_out_houses(shipped, held_out):
    figures = zero_shot(shipped, held_out)
    assert figures["views"] >= 60
    assert figures["category_top1"] > 0.8, figures
    assert figures["color_top1"] > 0.6, figures


def test_random_weights_are_the_floor(held_out):
    floor = load_clip("psljax/world-small", "random", seed=0)
    assert floor.model_id == "psljax/world-small/random-seed0"
    assert zero_shot(floor, held_out)["category_top1"] < 0.5


def test_label_views_takes_the_object_covering_most_of_the_centre():
    prim_obj = np.array([[STRUCTURE, 0, 1, 1, 2]])         # primitive -> object id (one scene)
    ids = np.full((4, 8, 8), -1)                            # floor everywhere; centre = rows/cols 2..5 (16 px)
    ids[0, 2:4, 2:6] = 2                                    # object 1: 8 of 16 centre pixels (primitive 2) ...
    ids[0, 4, 2:4] = 3                                      # ... +2 (primitive 3, same object)
    ids[0, 4:6, 4:6] = 4                                    # object 2: 4
    ids[0, :, :2] = 4                                       # outside the centre: does not count
    ids[1, 2, 2] = 1                                        # object 0: 1 of 16 < MIN_OBJECT_FRACTION
    ids[1, 3:6, 2:6] = 0                                    # structure: 12 of 16 -> a wall
    ids[2, 2:4, 2:6] = 0                                    # structure 8 of 16 -> still a wall (>= half)
    ids[3, 2:3, 2:6] = 0                                    # structure 4 of 16 -> a room
    labels = vdata.label_views(np.repeat(prim_obj, 4, axis=0), ids)
    np.testing.assert_array_equal(labels, [1, vdata.WALL, vdata.WALL, vdata.ROOM])


def test_captions_state_the_scene_attributes():
    scene = generate_house(house_seeds("train", 1)[0])
    for obj in scene.objects:
        caps = vdata.object_captions(scene, obj)
        assert len(caps) == vdata.CAPTIONS_PER_LABEL
        assert all(episodes.category_text(obj.category) in c or obj.material in c or obj.color in c for c in caps)
        assert vdata.category_prompt(obj.category) in caps and vdata.material_prompt(obj.material) in caps
        if obj.category in episodes.UNCOLOURED:
            assert vdata.color_prompt(obj.color) not in caps
        else:
            assert vdata.color_prompt(obj.color) in caps and f"a {obj.color} {obj.material} " \
                f"{episodes.category_text(obj.category)}" in caps


def test_clip_loss_matches_a_numpy_reference():
    rng = np.random.default_rng(0)
    img, txt = rng.normal(size=(2, 5, 8)).astype(np.float32)
    tokens = np.array([0, 1, 1, 2, 3])                      # captions 1 and 2 are the same text
    same = tokens[:, None] == tokens[None]
    scale = np.log(20.0)
    loss, acc = vpretrain.clip_loss(jnp.asarray(img), jnp.asarray(txt), jnp.float32(scale), jnp.asarray(same))
    i = img / np.linalg.norm(img, axis=1, keepdims=True)
    t = txt / np.linalg.norm(txt, axis=1, keepdims=True)
    logits = 20.0 * i @ t.T
    ref = 0.0
    for lg, tg in ((logits, same), (logits.T, same.T)):
        logp = lg - np.log(np.exp(lg).sum(axis=1, keepdims=True))
        ref += -np.mean([(logp[r] * tg[r] / tg[r].sum()).sum() for r in range(5)]) / 2
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
    np.testing.assert_allclose(float(acc), np.mean(same[np.arange(5), logits.argmax(1)]))


def test_pretrain_smoke_writes_a_loadable_checkpoint(tmp_path):
    out = str(tmp_path / "w.npz")
    args = vpretrain.parse_args(["--houses", "2", "--images", "16", "--batch", "8", "--steps", "2",
                                 "--steps-per-call", "2", "--lowres", "0.5", "--embed-dim", "32", "--image-width", "8",
                                 "--text-width", "32", "--text-layers", "1", "--cache-dir", "", "--out", out])
    card = vpretrain.pretrain(args)
    assert card["training"]["steps"] == 2 and np.isfinite(card["training"]["final_loss"])
    with open(str(tmp_path / "w.json")) as f:
        assert json.load(f)["sha256"] == vmodel.sha256(out)
    clip = load_clip("psljax/world-small", out)
    assert clip.model_id == f"psljax/world-small/file-{vmodel.sha256(out)[:12]}" and clip.embed_dim == 32
    tokens = jnp.asarray(tokenize(["a bed"], clip))
    chex.assert_shape(encode_text(clip, clip.params["text"], tokens), (1, 32))


def test_pretrain_rejects_bad_sizes_before_rendering():
    with pytest.raises(ValueError, match="--batch 64 is larger than the dataset"):
        vpretrain.check_args(vpretrain.parse_args(["--images", "16", "--batch", "64"]))
    with pytest.raises(ValueError, match="at least one training house"):
        vpretrain.check_args(vpretrain.parse_args(["--houses", "0"]))
    with pytest.raises(ValueError, match="no house seeds"):
        vdata.make_dataset([], 16)
    with pytest.raises(ValueError, match="give more houses"):
        vdata.make_dataset(house_seeds("train", 1), 10_000)


def test_corrupt_or_mismatched_weights_are_clear_errors(tmp_path):
    bad = str(tmp_path / "bad.npz")
    shutil.copy(vmodel.SHIPPED_WEIGHTS, bad)
    with open(bad, "r+b") as f:
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ValueError, match="sha256"):
        vmodel.load_checkpoint(bad, vmodel.shipped_card()["sha256"])
    with pytest.raises(ValueError, match="not a readable .npz"):
        vmodel.load_checkpoint(bad)
    config = vmodel.VLMConfig(embed_dim=16, image_width=8, text_width=32, text_layers=1)
    params = vmodel.init_params(config, jax.random.key(0))
    path = str(tmp_path / "small.npz")

    def rewrite(**change):
        vmodel.save_checkpoint(path, config, params)
        with np.load(path) as z:
            arrays = dict(z)
        arrays["__config__"] = np.asarray(json.dumps({**json.loads(config.to_json()), **change}))
        np.savez(path, **arrays)

    rewrite(embed_dim=64)
    with pytest.raises(ValueError, match=r"has shape \(.*\), the config \(embed_dim=64, vocab_size=49408\) needs"):
        vmodel.load_checkpoint(path)
    rewrite(vocab_size=1000)
    with pytest.raises(ValueError, match="tokenizer 'RN50' has 49408 tokens, the text tower's embedding table 1000"):
        vmodel.load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="not found"):
        load_clip("psljax/world-small", str(tmp_path / "missing.npz"))


def test_modality_gap_matches_a_loop_over_pairs():
    rng = np.random.default_rng(0)
    labels = np.array(["bed", "chair", "bed", "sofa", "chair", "bed", "sofa"])
    unit = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
    image, text = unit(rng.normal(size=(7, 5))), unit(rng.normal(size=(7, 5)))
    same, other = [], []
    for i in range(7):
        for j in range(7):
            if i != j:
                (same if labels[i] == labels[j] else other).append(image[i] @ image[j])
    got = modality_gap(image, text, labels)
    np.testing.assert_allclose(got["gap"], np.linalg.norm(image.mean(0) - text.mean(0)), rtol=1e-12)
    np.testing.assert_allclose(got["cos_paired"], np.mean([image[i] @ text[i] for i in range(7)]), rtol=1e-12)
    np.testing.assert_allclose(got["cos_image_same"], np.mean(same), rtol=1e-12)
    np.testing.assert_allclose(got["cos_image_other"], np.mean(other), rtol=1e-12)
    twin = modality_gap(image, image, labels)      # text that is the image: no gap
    assert twin["gap"] < 1e-12 and abs(twin["cos_paired"] - 1) < 1e-12
    with pytest.raises(ValueError, match="labels"):
        modality_gap(image, text, labels[:3])
    with pytest.raises(ValueError, match="two labels"):
        modality_gap(image, text, np.full(7, "bed"))
