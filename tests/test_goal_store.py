"""Goal-view store: Eq. 1 vs a NumPy loop, view selection, files and checks, and the builder
(renderer + a tiny random-weight open_clip model) against direct renders; text queries on the same
CLIP against open_clip torch."""
import dataclasses
import math

import chex
import jax.numpy as jnp
import numpy as np
import open_clip
import pytest
import torch

from envs import render
from envs.scene import Primitive, Room, Scene, SceneObject, stack_scenes
from psljax import goal_store as gs
from psljax import text_queries as tq
from psljax.clip import bundle_from_torch, preprocess

# A one-layer ViT with average pooling: at random init its embeddings still vary with the image
# (a random ResNet's attention pool gives nearly the same embedding for every view).
TINY = {"embed_dim": 32, "vision_cfg": {"layers": 1, "width": 32, "head_width": 16, "patch_size": 8, "image_size": 32,
                                        "pool_type": "avg"},
        "text_cfg": {"context_length": 16, "width": 32, "heads": 2, "layers": 1}}


def numpy_entropy(v: np.ndarray, q: np.ndarray, tau: float) -> np.ndarray:
    out = np.zeros(v.shape[:-1])
    for idx in np.ndindex(v.shape[:-1]):
        logits = np.array([tau * v[idx] @ qc / (np.linalg.norm(v[idx]) * np.linalg.norm(qc)) for qc in q])
        p = np.exp(logits - logits.max())
        p /= p.sum()
        out[idx] = -sum(pc * math.log(pc) for pc in p if pc > 0) / math.log(len(q))
    return out


@pytest.mark.parametrize("tau", [1.0, 14.3, 100.0])
def test_view_entropy_matches_numpy(tau):
    rng = np.random.default_rng(0)
    v, q = rng.normal(size=(3, 5, 24)), rng.normal(size=(6, 24)) * 4.0
    got = gs.view_entropy(jnp.asarray(v, jnp.float32), jnp.asarray(q, jnp.float32), tau)
    chex.assert_shape(got, (3, 5))
    np.testing.assert_allclose(got, numpy_entropy(v, q, tau), rtol=2e-4, atol=1e-5)


def test_view_entropy_limits_and_errors():
    q = jnp.eye(6, 8)
    uniform = jnp.zeros((8,)).at[7].set(1.0)  # orthogonal to every q_c: equal logits
    np.testing.assert_allclose(gs.view_entropy(uniform, q, 100.0), 1.0, rtol=1e-6)
    one_hot = gs.view_entropy(3.0 * q[2], q, 100.0)  # cos 1 vs 0 at tau 100: p ~ 1 - 5e-43
    assert 0.0 <= float(one_hot) < 1e-6
    np.testing.assert_allclose(gs.view_entropy(uniform, jnp.eye(2, 8), 100.0), 1.0, rtol=1e-6)  # / log 2
    with pytest.raises(AssertionError, match=r"view_entropy: view_emb must be \(\.\.\., 8\)"):
        gs.view_entropy(jnp.ones((4, 5)), q, 100.0)
    with pytest.raises(AssertionError, match=r"view_entropy: text_emb must be \(C >= 2, D\)"):
        gs.view_entropy(jnp.ones((4, 8)), q[:1], 100.0)


def test_select_views_and_grid():
    rng = np.random.default_rng(1)
    ent = rng.random((4, 36)).astype(np.float32)
    ent[0, 5] = ent[0, 9]  # a tie: the lower index first
    idx = np.asarray(gs.select_views(jnp.asarray(ent), 10))
    np.testing.assert_array_equal(idx, np.argsort(ent, axis=1, kind="stable")[:, :10])
    with pytest.raises(ValueError, match="k = 37"):
        gs.select_views(jnp.asarray(ent), 37)
    yaw, pitch = gs.view_grid(12, (0.0, -30.0, 30.0))
    chex.assert_shape([yaw, pitch], (36,))
    np.testing.assert_allclose(np.degrees(yaw[:12]), np.arange(12) * 30.0, atol=1e-4)
    np.testing.assert_allclose(np.degrees(pitch), np.repeat([0.0, -30.0, 30.0], 12), atol=1e-4)
    s = gs.StoreSettings(clip_id="x", temperature=100.0, gvs=False)
    yaw, pitch = s.candidate_views()
    np.testing.assert_allclose(np.degrees(yaw), [0, 90, 180, 270], atol=1e-4)
    assert s.views_kept == 4 and not pitch.any()


def test_keep_goal_views_vs_numpy():
    rng = np.random.default_rng(2)
    emb, text = rng.normal(size=(3, 36, 16)), rng.normal(size=(6, 16))
    yaw, pitch = rng.uniform(-3, 3, (3, 36)), rng.uniform(-0.5, 0.5, (3, 36))
    s = gs.StoreSettings(clip_id="x", temperature=5.0, num_keep=10)
    kept = gs.keep_goal_views(emb, yaw, pitch, text, s)
    ent = numpy_entropy(emb, text, 5.0)
    order = np.argsort(ent, axis=1, kind="stable")[:, :10]
    pick = lambda a: np.take_along_axis(a, order, 1)  # noqa: E731
    np.testing.assert_allclose(kept["entropy"], pick(ent), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(kept["yaw"], pick(yaw), rtol=1e-6)
    np.testing.assert_allclose(kept["pitch"], pick(pitch), rtol=1e-6)
    unit = emb / np.linalg.norm(emb, axis=-1, keepdims=True)
    chex.assert_type(kept["embeddings"], np.float16)
    chex.assert_shape(kept["embeddings"], (3, 10, 16))
    np.testing.assert_allclose(kept["embeddings"], np.take_along_axis(unit, order[..., None], 1), atol=1e-3)
    zson = gs.keep_goal_views(emb[:, :4], yaw[:, :4], pitch[:, :4], text, gs.StoreSettings("x", 30.0, gvs=False))
    np.testing.assert_allclose(zson["yaw"], yaw[:, :4], rtol=1e-6)


def test_keep_goal_views_with_zson_views_vs_numpy():
    """The goal-view mix: the num_keep lowest-entropy views, then ZSON's 4 pitch-0 views picked
    out of the candidate grid by hand (pitch circles -30, 0, +30 deg of 8 yaws: indices 8, 10, 12, 14)."""
    rng = np.random.default_rng(4)
    emb, text = rng.normal(size=(3, 24, 16)), rng.normal(size=(6, 16))
    yaw, pitch = rng.uniform(-3, 3, (3, 24)), rng.uniform(-0.5, 0.5, (3, 24))
    s = gs.StoreSettings(clip_id="x", temperature=5.0, num_yaws=8, pitches_deg=(-30.0, 0.0, 30.0), num_keep=4,
                         zson_views=True)
    assert s.views_kept == 8 and s.zson_view_indices().tolist() == [8, 10, 12, 14]
    kept = gs.keep_goal_views(emb, yaw, pitch, text, s)
    order = np.argsort(numpy_entropy(emb, text, 5.0), axis=1, kind="stable")[:, :4]
    order = np.concatenate([order, np.tile([8, 10, 12, 14], (3, 1))], axis=1)
    np.testing.assert_allclose(kept["yaw"], np.take_along_axis(yaw, order, 1), rtol=1e-6)
    np.testing.assert_allclose(kept["pitch"], np.take_along_axis(pitch, order, 1), rtol=1e-6)
    chex.assert_shape(kept["embeddings"], (3, 8, 16))
    assert "zson_views" in s.to_json() and "zson_views" not in gs.StoreSettings("x", 5.0).to_json()  # old names kept
    for bad in (dict(gvs=False), dict(pitches_deg=(-30.0, 30.0)), dict(num_yaws=6)):
        with pytest.raises(ValueError, match="zson_views"):
            gs.StoreSettings(clip_id="x", temperature=5.0, num_keep=4, zson_views=True, **bad)


def random_store(s=2, g=3, d=8, settings=None, seed=0):
    settings = settings or gs.StoreSettings(clip_id="tiny/random-seed0", temperature=14.3, image_size=32)
    v = settings.views_kept
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(s, g, v, d))
    return gs.GoalViewStore(
        embeddings=(emb / np.linalg.norm(emb, axis=-1, keepdims=True)).astype(np.float16),
        yaw=rng.uniform(-3, 3, (s, g, v)).astype(np.float32), pitch=np.zeros((s, g, v), np.float32),
        entropy=rng.random((s, g, v)).astype(np.float32), goal_xy=rng.uniform(0, 4, (s, g, 2)).astype(np.float32),
        house_seeds=np.arange(s) + 100, settings=settings)


def test_store_file_round_trip_and_checks(tmp_path):
    store = random_store()
    path = str(tmp_path / "store.npz")
    gs.save_goal_store(store, path)
    back = gs.load_goal_store(path, clip_id="tiny/random-seed0", settings=store.settings)
    assert back.settings == store.settings
    for name in ("embeddings", "yaw", "pitch", "entropy", "goal_xy", "house_seeds"):
        np.testing.assert_array_equal(getattr(back, name), getattr(store, name))
    with pytest.raises(ValueError, match="'tiny/random-seed0'.*'RN50/openai'"):
        gs.load_goal_store(path, clip_id="RN50/openai")
    other = gs.StoreSettings(clip_id="tiny/random-seed0", temperature=14.3, image_size=64, pitches_deg=(0.0,))
    with pytest.raises(ValueError, match=r"image_size: 32 \(file\) vs 64.*pitches_deg"):
        gs.load_goal_store(path, settings=other)

    raw = open(path, "rb").read()
    (tmp_path / "cut.npz").write_bytes(raw[:-100])
    with pytest.raises(ValueError, match="unreadable or incomplete"):
        gs.load_goal_store(str(tmp_path / "cut.npz"))
    with np.load(path) as f:
        fields = dict(f)
    fields["yaw"] = fields["yaw"] + 0.5
    np.savez(tmp_path / "tampered.npz", **fields)
    with pytest.raises(ValueError, match="corrupt"):
        gs.load_goal_store(str(tmp_path / "tampered.npz"))


def test_store_checks_shapes_and_values(tmp_path):
    store = random_store()
    bad = store.embeddings.astype(np.float32)
    bad[1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="embeddings holds non-finite"):
        gs.save_goal_store(dataclasses.replace(store, embeddings=bad), str(tmp_path / "a.npz"))
    with pytest.raises(ValueError, match=r"yaw has shape \(2, 3, 9\)"):
        gs.check_store(dataclasses.replace(store, yaw=np.zeros((2, 3, 9), np.float32)))
    zson = random_store(settings=gs.StoreSettings("x", 10.0, gvs=False))
    with pytest.raises(ValueError, match="4 views per goal but settings keep 10"):
        gs.check_store(dataclasses.replace(zson, settings=store.settings))
    with pytest.raises(ValueError, match="other settings"):
        gs.stack_stores([store, random_store(settings=gs.StoreSettings("y", 14.3, image_size=32))])
    both = gs.stack_stores([store, random_store(seed=1)])
    chex.assert_shape(both.embeddings, (4, 3, 10, 8))


# ----------------------------------------------------------------------------------------------
# The builder, with a real renderer and a tiny random-weight CLIP.


def box(pos, half, color, material="wood", object_id=-1, yaw=0.0):
    return Primitive("box", tuple(pos), yaw, tuple(half), tuple(color), material, object_id)


def tiny_house(seed: int) -> Scene:
    """A 5 m x 4 m room with four walls, a red chair-like box and a blue bed-like box."""
    walls = (box((2.5, -0.05, 1.3), (2.6, 0.05, 1.3), (0.9, 0.9, 0.85)),
             box((2.5, 4.05, 1.3), (2.6, 0.05, 1.3), (0.9, 0.9, 0.85)),
             box((-0.05, 2.0, 1.3), (0.05, 2.0, 1.3), (0.8, 0.85, 0.9)),
             box((5.05, 2.0, 1.3), (0.05, 2.0, 1.3), (0.8, 0.85, 0.9)))
    def obj(i, category, color, rgb, pos, half):
        prim = box((pos[0], pos[1], half[2]), half, rgb, "fabric", i)
        lo, hi = np.subtract(prim.pos, half), np.add(prim.pos, half)
        return SceneObject(i, category, color, "fabric", "medium", (pos[0], pos[1], 0.0), 0.0,
                           (tuple(lo), tuple(hi)), 0, (prim,))
    objects = (obj(0, "chair", "red", (0.78, 0.12, 0.12), (1.0, 1.0 + 0.3 * (seed % 2)), (0.25, 0.25, 0.45)),
               obj(1, "bed", "blue", (0.15, 0.3, 0.8), (4.0, 3.0), (0.8, 0.6, 0.3)))
    room = Room(0, "bedroom", (0.0, 0.0, 5.0, 4.0), (0.6, 0.5, 0.4), "wood", (0.9, 0.9, 0.85), "stone")
    return Scene(seed, "train", (room,), walls, objects)


@pytest.fixture(scope="module")
def tiny_clip():
    torch.manual_seed(0)
    model = open_clip.CLIP(**TINY).eval()
    return model, bundle_from_torch(model, TINY, "tiny/random-seed0", tokenizer_name="RN50")


def settings_for(clip, **kw):
    """Store settings for the tiny CLIP; tau 100 (OpenAI's) rather than its initial 14.3, for a
    wider spread of entropies."""
    return gs.StoreSettings(clip_id=clip.model_id, **{"temperature": 100.0, "image_size": 32, **kw})


def test_build_house_store_matches_direct_renders(tiny_clip):
    model, clip = tiny_clip
    settings = settings_for(clip, num_keep=5, num_yaws=6)
    text = tq.object_text_query(tq.clip_text_encoder(clip), settings.categories, settings.template)
    scene = tiny_house(0)
    goal_xy = np.array([[2.5, 2.0], [1.5, 3.0]], np.float32)
    store = gs.build_house_store(scene, goal_xy, gs.make_view_embedder(clip, settings), text, settings, batch_size=16)
    chex.assert_shape(store.embeddings, (1, 2, 5, 32))
    assert store.house_seeds.tolist() == [0]

    # Reference: the 18 candidate views of each goal posed by hand, rendered as one batch (the
    # builder pads its batches of 16 across goals) and embedded by open_clip torch.
    offsets, pitches = settings.candidate_views()
    base = gs.base_yaws(0, 2)
    packed = stack_scenes([scene])
    for g in range(2):
        pos = np.tile([*goal_xy[g], settings.camera_height], (18, 1)).astype(np.float32)
        rgb, _ = render.render_batch(packed, np.zeros(18, np.int32), pos, base[g] + offsets, pitches,
                                     height=32, width=32, hfov_deg=90.0)
        x = np.asarray(preprocess(rgb, clip.image_size, clip.mean, clip.std))
        with torch.no_grad():
            emb = model.encode_image(torch.from_numpy(x.copy()).permute(0, 3, 1, 2)).numpy()
        ent = numpy_entropy(emb, np.asarray(text), settings.temperature)
        order = np.argsort(ent, kind="stable")[:5]
        assert ent.max() - ent.min() > 0.05  # views differ, so the ranking means something
        np.testing.assert_allclose(store.entropy[0, g], ent[order], atol=1e-4)
        want_yaw = (base[g] + offsets[order] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(np.cos(store.yaw[0, g] - want_yaw), 1.0, atol=1e-6)
        np.testing.assert_allclose(store.pitch[0, g], pitches[order], atol=1e-6)
        unit = emb[order] / np.linalg.norm(emb[order], axis=1, keepdims=True)
        np.testing.assert_allclose(store.embeddings[0, g], unit, atol=2e-3)


def test_zson_views_are_the_no_gvs_stores_views(tiny_clip):
    """A mixed store of a real house keeps the GVS store's views, then exactly the views a no-GVS
    (ZSON) store of the same house and goals keeps: same yaws, pitch 0, same embeddings."""
    _, clip = tiny_clip
    text = tq.object_text_query(tq.clip_text_encoder(clip), gs.GOAL_CATEGORIES, gs.CATEGORY_TEMPLATE)
    scene, goal_xy = tiny_house(0), np.array([[2.5, 2.0], [1.5, 3.0]], np.float32)
    build = lambda st: gs.build_house_store(scene, goal_xy, gs.make_view_embedder(clip, st), text, st, batch_size=16)  # noqa: E731
    mix, gvs, zson = (build(settings_for(clip, num_keep=3, num_yaws=4, **kw))
                      for kw in (dict(zson_views=True), {}, dict(gvs=False)))
    chex.assert_shape(mix.embeddings, (1, 2, 7, 32))
    for name in ("yaw", "pitch", "entropy"):
        np.testing.assert_allclose(getattr(mix, name)[..., :3], getattr(gvs, name), atol=1e-5)
        np.testing.assert_allclose(getattr(mix, name)[..., 3:], getattr(zson, name), atol=1e-5)
    np.testing.assert_allclose(np.asarray(mix.embeddings[..., 3:, :], np.float32),
                               np.asarray(zson.embeddings, np.float32), atol=2e-3)
    assert np.all(mix.pitch[..., 3:] == 0)


def test_build_store_resumes(tiny_clip, tmp_path):
    _, clip = tiny_clip
    settings = settings_for(clip, num_keep=4, pitches_deg=(0.0,), num_yaws=6)
    out = str(tmp_path / "store.npz")
    kw = dict(num_goals=2, batch_size=16, make_scene=tiny_house, progress=False)
    assert gs.build_store([3], clip, settings, out, **kw) == [3]  # "interrupted" after one house
    assert gs.build_store([3, 4], clip, settings, out, **kw) == [4]
    store = gs.load_goal_store(out, clip_id=clip.model_id, settings=settings)
    assert store.house_seeds.tolist() == [3, 4]
    chex.assert_shape(store.embeddings, (2, 2, 4, 32))
    np.testing.assert_array_equal(store.goal_xy[0], gs.house_goal_points(tiny_house(3), 2))
    assert gs.build_store([3, 4], clip, settings, out, **kw) == []
    with pytest.raises(ValueError, match="other settings: image_size"):
        gs.build_store([3], clip, settings_for(clip, num_keep=4, pitches_deg=(0.0,), num_yaws=6, image_size=16),
                       out, **kw)


# ----------------------------------------------------------------------------------------------
# Text queries on the tiny CLIP, against open_clip torch.


def torch_text(model, texts):
    with torch.no_grad():
        z = model.encode_text(open_clip.get_tokenizer("RN50", context_length=16)(texts)).numpy()
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def test_text_queries_match_open_clip(tiny_clip):
    model, clip = tiny_clip
    encode = tq.clip_text_encoder(clip)
    z = tq.instance_text_query(encode, "It is a small red plastic chair.", "next to a blue bed in the bedroom",
                               tagger="rules")
    a, b = torch_text(model, ["small red plastic chair", "next to a blue bed in the bedroom"])
    np.testing.assert_allclose(z, (a + b) / 2, atol=1e-4)
    zs = tq.object_text_query(encode, ["chair", "tv_monitor"])  # the bare name, as ZSON and PSL embed it
    np.testing.assert_allclose(zs, torch_text(model, ["chair", "tv monitor"]), atol=1e-4)
    zs = tq.object_text_query(encode, ["chair", "tv_monitor"], "Find a {object}.")  # the paper's instruction
    np.testing.assert_allclose(zs, torch_text(model, ["Find a chair.", "Find a tv monitor."]), atol=1e-4)


def test_pilot_shares_vs_numpy():
    rng = np.random.default_rng(6)
    views, classes = rng.normal(size=(5, 7, 16)), rng.normal(size=(8, 16))
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    winners = [int(np.argmax([unit(v) @ unit(c) for c in classes])) for v in views.reshape(-1, 16)]
    want = np.array([winners.count(k) for k in range(8)]) / len(winners)
    np.testing.assert_allclose(gs.pilot_shares(views, classes), want)


def test_cli_build_and_report(tiny_clip, tmp_path, capsys):
    """The CLI on a generated two-room house, with and without GVS, then the Fig. II report."""
    from envs.scene import house_seeds
    from psljax.clip import CLIP_LOADERS, register_clip_loader

    register_clip_loader("tiny-test", lambda pretrained, seed, dtype: tiny_clip[1])
    try:
        common = ["--clip", "tiny-test", "--pretrained", "", "--houses", "train:1", "--num-goals", "2",
                  "--num-rooms", "2", "--image-size", "32", "--num-yaws", "4", "--batch-size", "16"]
        gs._main(["build", *common, "--pitches", "0,30", "--num-keep", "3", "--out", str(tmp_path / "gvs.npz")])
        gs._main(["build", *common, "--no-gvs", "--out", str(tmp_path / "zson.npz")])
        assert "1 houses (1 built now, 0 from shards)" in capsys.readouterr().out
        gvs = gs.load_goal_store(str(tmp_path / "gvs.npz"), clip_id=tiny_clip[1].model_id)
        zson = gs.load_goal_store(str(tmp_path / "zson.npz"))
        assert gvs.house_seeds.tolist() == zson.house_seeds.tolist() == house_seeds("train", 1)
        chex.assert_shape(gvs.embeddings, (1, 2, 3, 32))
        chex.assert_shape(zson.embeddings, (1, 2, 4, 32))
        assert set(np.round(np.degrees(gvs.pitch.ravel()))) <= {0.0, 30.0}
        assert np.all(np.diff(gvs.entropy, axis=-1) >= 0)  # lowest entropy first
        np.testing.assert_array_equal(gvs.goal_xy, zson.goal_xy)
        gs._main(["report", "--clip", "tiny-test", "--pretrained", "", str(tmp_path / "gvs.npz"),
                  str(tmp_path / "zson.npz")])
        table = capsys.readouterr().out.splitlines()
        from psljax import paper_report
        fig, _ = paper_report.fig2(str(tmp_path / "gvs.npz"), str(tmp_path / "zson.npz"), tiny_clip[1])
    finally:
        CLIP_LOADERS.pop("tiny-test")
    assert "GVS (6 views)" in table[0] and "no GVS (8 views)" in table[0]
    rows = {line.split()[0]: [float(x.rstrip("%")) for x in line.split()[1:]] for line in table[1:]}
    assert list(rows) == [*gs.GOAL_CATEGORIES, "wall", "room"]
    np.testing.assert_allclose(np.sum(list(rows.values()), axis=0), 100.0, atol=0.5)
    # Fig. II's by-pitch table of the GVS store: a row per kept pitch, its share of the store's views,
    # and class shares that add up to 100 within the row and, weighted by the shares, to the GVS column.
    by_pitch = [[float(c.split()[0]) for c in line.strip("|").split("|")] for line in fig.splitlines()
                if line[:3] in ("| +", "| -") and line[3].isdigit()]
    kept = sorted(set(np.round(np.degrees(gvs.pitch.ravel()))))
    assert [r[0] for r in by_pitch] == kept
    np.testing.assert_allclose(sum(r[1] for r in by_pitch), 100.0, atol=0.2)
    np.testing.assert_allclose([sum(r[2:]) for r in by_pitch], 100.0, atol=0.5)
    np.testing.assert_allclose(np.sum([np.multiply(r[1] / 100, r[2:]) for r in by_pitch], axis=0),
                               [v[0] for v in rows.values()], atol=0.6)


def test_pilot_shares_by_pitch_vs_numpy():
    rng = np.random.default_rng(7)
    views, classes = rng.normal(size=(4, 6, 16)), rng.normal(size=(5, 16))
    pitch = np.radians(rng.choice([-30.0, 0.0, 30.0], size=(4, 6)))
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    winners = np.array([int(np.argmax([unit(v) @ unit(c) for c in classes])) for v in views.reshape(-1, 16)])
    deg = np.degrees(pitch).reshape(-1)
    levels, at, by = gs.pilot_shares_by_pitch(views, pitch, classes)
    np.testing.assert_allclose(levels, sorted(set(np.round(deg, 3))))
    for p, a, row in zip(levels, at, by):
        mine = winners[np.isclose(deg, p)]
        np.testing.assert_allclose(a, len(mine) / len(deg))
        np.testing.assert_allclose(row, [np.mean(mine == k) for k in range(5)])
    with pytest.raises(ValueError, match="pitches"):
        gs.pilot_shares_by_pitch(views, pitch[:2], classes)
