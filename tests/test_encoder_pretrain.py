"""Encoder pretraining (the OVRL stand-in): InfoNCE against a NumPy loop, place pairs in real
houses, a short real pretraining that lowers its loss, and its weights starting a real agent."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs.tiny import get_config
from envs.config import AgentConfig
from envs.geodesic import footprint_boxes, rect_distance
from envs.scene import generate_house
from psljax import config_check, encoder_pretrain as ep, experiment, networks, ppo, training

SETTINGS = ep.PretrainSettings(pairs=64, steps=12, batch=32, lr=3e-3, seed=0)


def test_info_nce_matches_a_numpy_loop():
    rng = np.random.default_rng(0)
    u, v = (rng.normal(size=(6, 5)) for _ in range(2))
    u, v = u / np.linalg.norm(u, axis=1, keepdims=True), v / np.linalg.norm(v, axis=1, keepdims=True)
    tau = 0.2
    total = 0.0
    for i in range(6):  # row i against every column, and column i against every row
        row = np.array([u[i] @ v[j] / tau for j in range(6)])
        col = np.array([u[j] @ v[i] / tau for j in range(6)])
        total += -(row[i] - np.log(np.sum(np.exp(row)))) - (col[i] - np.log(np.sum(np.exp(col))))
    got = float(ep.info_nce(jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32), tau))
    np.testing.assert_allclose(got, total / 12, rtol=1e-5)


def test_pairs_are_two_views_of_one_place():
    scenes = [generate_house(s, num_rooms=2) for s in (0, 1)]
    agent = AgentConfig()
    p = ep.sample_pairs(scenes, 200, np.random.default_rng(0), SETTINGS, agent)
    shift = np.linalg.norm(p["xy_b"] - p["xy_a"], axis=1)
    assert shift.max() <= SETTINGS.shift_m + 1e-6 and (shift > 0).mean() > 0.5
    turn = np.degrees(np.abs((p["yaw_b"] - p["yaw_a"] + np.pi) % (2 * np.pi) - np.pi))
    assert turn.max() <= SETTINGS.turn_deg + 1e-3
    assert set(np.round(np.degrees(p["pitch"])).tolist()) <= {-agent.tilt_deg, 0.0, agent.tilt_deg}
    for s, sc in enumerate(scenes):  # both cameras stand where the agent fits
        boxes, _ = footprint_boxes(sc, agent.height)
        rows = p["scene"] == s
        for key in ("xy_a", "xy_b"):
            assert rect_distance(p[key][rows], boxes).min() > agent.radius + agent.clearance


@pytest.fixture(scope="module")
def pretrained_file(tmp_path_factory):
    """A real, short pretraining of the tiny recipe's encoder on two real houses, written to disk."""
    config = get_config()
    acfg = networks.agent_config(config.agent)
    scenes = [generate_house(s, num_rooms=2) for s in (0, 1)]
    poses = ep.sample_pairs(scenes, SETTINGS.pairs, np.random.default_rng(0), SETTINGS)
    a, b = ep.render_pairs(scenes, poses, image_size=int(config.env.image_size), hfov_deg=float(config.env.hfov_deg),
                           camera_height=AgentConfig().camera_height, batch=64)
    params, losses = ep.pretrain(acfg, a, b, SETTINGS, augment_cfg=None, progress=False)
    path = str(tmp_path_factory.mktemp("enc") / "encoder.npz")
    ep.save_encoder(path, params, ep.encoder_meta(acfg))
    return path, params, losses, a


def test_pretraining_lowers_the_contrastive_loss(pretrained_file):
    _, _, losses, _ = pretrained_file
    assert np.isfinite(losses).all()
    # 64 pairs, batches of 32: chance is log 32 = 3.47; a few epochs on the same pairs must beat it
    assert np.mean(losses[-3:]) < np.mean(losses[:3]) - 0.2


def test_pretrained_weights_start_the_agents_encoder(pretrained_file, tmp_path):
    """training.initial_runner puts the file's weights into the encoder and leaves the rest of the
    random init as it was; the agent's encoder then computes what the pretrained one did."""
    path, params, _, frames = pretrained_file
    config = get_config()
    ex = experiment.build(config, cache_dir=str(tmp_path))
    trainer = ppo.make_train(config, ex.env, ex.clip_fn)
    frozen = experiment.frozen_params(ex, config)
    key = jax.random.key(0)
    plain = training.initial_runner(trainer, config, key, frozen)
    config.encoder_init = path
    started = training.initial_runner(trainer, config, key, frozen)
    p0, p1 = plain.learner.params["params"], started.learner.params["params"]
    for name in p0:
        same = all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(p0[name]), jax.tree.leaves(p1[name])))
        assert same == (name != "encoder"), name
    acfg = networks.agent_config(config.agent)
    enc = networks.observation_encoder(acfg)
    x = jnp.asarray(frames[:4], jnp.float32)
    np.testing.assert_allclose(enc.apply({"params": p1["encoder"]}, x),
                               enc.apply({"params": params["params"]["encoder"]}, x), rtol=1e-6, atol=1e-6)


def test_bad_encoder_files_fail_in_the_config_check(pretrained_file, tmp_path):
    path, _, _, _ = pretrained_file
    config = get_config()
    config.encoder_init = str(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="encoder_init file .*missing.npz does not exist"):
        config_check.validate(config)
    config = get_config()
    config.encoder_init = path
    config.agent.encoder_width = 16
    with pytest.raises(ValueError, match=r"pretrained for agent.encoder_width = 8, but this agent has 16"):
        config_check.validate(config)
    config = get_config()
    config.encoder_init = path
    config.agent.kind = "semantic_only"
    with pytest.raises(ValueError, match="no rgb-only observation encoder"):
        config_check.validate(config)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    config = get_config()
    config.encoder_init = str(bad)
    with pytest.raises(ValueError, match="is not an encoder_pretrain file"):
        config_check.validate(config)


def test_a_frozen_encoder_keeps_its_pretrained_weights(pretrained_file, tmp_path):
    """With encoder_frozen, two real PPO updates leave the encoder's weights exactly as the file
    gave them (no gradient, no weight decay) and move the rest of the agent."""
    path, params, _, _ = pretrained_file
    config = get_config()
    config.encoder_init, config.encoder_frozen = path, True
    config.total_steps = 2 * config.ppo.num_envs * config.ppo.rollout_len
    runner, _ = training.train(config, str(tmp_path / "run"), cache_dir=str(tmp_path), progress=False)
    trained = jax.device_get(runner.learner.params["params"])
    for a, b in zip(jax.tree.leaves(trained["encoder"]), jax.tree.leaves(params["params"]["encoder"])):
        np.testing.assert_array_equal(a, b)
    config = get_config()
    ex = experiment.build(config, cache_dir=str(tmp_path))
    start = ppo.make_train(config, ex.env, ex.clip_fn).init(jax.random.key(config.seed), experiment.frozen_params(ex, config))
    moved = [not np.array_equal(a, b) for name in trained if name != "encoder"
             for a, b in zip(jax.tree.leaves(trained[name]), jax.tree.leaves(start.learner.params["params"][name]))]
    assert moved and all(moved)


def test_a_frozen_encoder_runs_once_per_frame(tmp_path):
    """With encoder_frozen the rollout stores the encoder's output z_o in place of the frame, and
    the PPO loss on it equals the loss that runs the encoder again on the stored frames."""
    config = get_config()
    ex = experiment.build(config, cache_dir=str(tmp_path))
    frozen = experiment.frozen_params(ex, config)
    trainers = {}
    for flag in (False, True):
        config.encoder_frozen = flag
        trainers[flag] = ppo.make_train(config, ex.env, ex.clip_fn)
    runner = trainers[False].init(jax.random.key(0), frozen)
    params, key = runner.learner.params, jax.random.key(1)
    out = {flag: jax.jit(t.collect)(params, frozen, runner.actors, key) for flag, t in trainers.items()}
    (_, stored, adv, target, _), (_, frames, adv_f, target_f, _) = out[True], out[False]
    assert "rgb" not in stored.obs and "rgb" in frames.obs
    assert stored.obs["z_o"].shape == frames.action.shape + (config.agent.embed_dim,)
    np.testing.assert_array_equal(stored.action, frames.action)
    np.testing.assert_allclose(adv, adv_f, rtol=1e-5, atol=1e-6)
    carry0 = runner.actors.carry.core
    loss = {flag: jax.jit(trainers[flag].loss)(params, carry0, traj, adv_f, target_f)[0]
            for flag, traj in ((True, stored), (False, frames))}
    np.testing.assert_allclose(float(loss[True]), float(loss[False]), rtol=1e-5)


def test_freezing_needs_an_observation_encoder():
    config = get_config()
    config.encoder_frozen, config.agent.kind = True, "semantic_only"
    with pytest.raises(ValueError, match="encoder_frozen = True: agent.kind = 'semantic_only' has no learnable"):
        config_check.validate(config)


def test_the_shipped_default_encoder_tells_unseen_places_apart():
    """configs/default.py starts from pretrained/encoder-default/encoder.npz: it fits the default's
    agent, and on view pairs of held-out val houses its z_O finds a view's partner among 128
    far more often than a random init does (measured: about 85 % against 18 %)."""
    from configs.default import get_config as default_config
    from envs.config import GOAL_VIEW_HFOV_DEG
    config = default_config()
    config_check.validate(config)
    acfg = networks.agent_config(config.agent)
    encoder = ep.load_encoder(config.encoder_init, acfg)
    scenes = [experiment.make_house(config, s) for s in config_check.parse_houses("val:8")]
    poses = ep.sample_pairs(scenes, 256, np.random.default_rng(1), ep.PretrainSettings(), AgentConfig())
    a, _ = ep.render_pairs(scenes, poses, image_size=int(config.env.image_size), hfov_deg=float(config.env.hfov_deg),
                           camera_height=AgentConfig().camera_height, batch=256)
    _, b = ep.render_pairs(scenes, poses, image_size=int(config.env.image_size), hfov_deg=GOAL_VIEW_HFOV_DEG,
                           camera_height=AgentConfig().camera_height, batch=256)
    enc = networks.observation_encoder(acfg)
    random_init = enc.init(jax.random.key(0), jnp.asarray(a[:2], jnp.float32))["params"]
    hits = {}
    for name, params in (("random", random_init), ("shipped", encoder)):
        za = enc.apply({"params": params}, jnp.asarray(a, jnp.float32))
        zb = enc.apply({"params": params}, jnp.asarray(b, jnp.float32))
        za, zb = (z / jnp.linalg.norm(z, axis=-1, keepdims=True) for z in (za, zb))
        hits[name] = np.mean([float(jnp.mean(jnp.argmax(za[s:s + 128] @ zb[s:s + 128].T, -1) == jnp.arange(128)))
                              for s in (0, 128)])
    assert hits["shipped"] > 0.6 and hits["shipped"] > hits["random"] + 0.3, hits


LOCALISE = ep.PretrainSettings(objective="localise", pairs=128, steps=40, batch=32, lr=3e-3, views_per_goal=8,
                               radius_m=2.0, seed=0)


def test_goal_views_and_their_places_in_the_agents_frame():
    """Blocks of views_per_goal rows share one goal view (at one of the store's pitches, where an
    agent fits); agent views stand within radius_m of it where an agent fits; pointgoal equals a
    per-row loop."""
    scenes = [generate_house(s, num_rooms=2) for s in (0, 1)]
    agent = AgentConfig()
    q = ep.sample_goal_views(scenes, 200, np.random.default_rng(0), LOCALISE, agent, (0.0, -30.0, 30.0))
    for key in ("scene", "xy_g", "yaw_g", "pitch_g"):
        block = q[key].reshape((25, 8) + q[key].shape[1:])
        assert (block == block[:, :1]).all(), key
    assert set(np.round(np.degrees(q["pitch_g"])).tolist()) == {0.0, -30.0, 30.0}
    dist = np.linalg.norm(q["xy"] - q["xy_g"], axis=1)
    assert dist.max() <= LOCALISE.radius_m + 1e-5 and (dist > 0).mean() > 0.9 and (dist < 1).mean() > 0.2
    for s, sc in enumerate(scenes):
        boxes, _ = footprint_boxes(sc, agent.height)
        rows = q["scene"] == s
        assert rect_distance(q["xy"][rows], boxes).min() > agent.radius + agent.clearance
        assert rect_distance(q["xy_g"][rows], boxes).min() > agent.radius + agent.clearance
    for i in range(200):
        dx, dy = q["xy_g"][i] - q["xy"][i]
        phi = np.arctan2(dy, dx) - q["yaw"][i]
        np.testing.assert_allclose(q["pointgoal"][i], [np.hypot(dx, dy), np.cos(phi), np.sin(phi)], atol=1e-5)


@pytest.fixture(scope="module")
def localiser_file(tmp_path_factory):
    """A real, short 'localise' pretraining of the tiny recipe's FiLM encoder (embed_norm 'rms', so
    the conditioning's scale matters) on two real houses with the tiny VLM, written to disk."""
    from envs.config import GOAL_VIEW_HFOV_DEG
    config = get_config()
    config.agent.encoder_film, config.agent.embed_norm = True, "rms"
    acfg = networks.agent_config(config.agent)
    scenes = [generate_house(s, num_rooms=2) for s in (0, 1)]
    q = ep.sample_goal_views(scenes, LOCALISE.pairs, np.random.default_rng(0), LOCALISE)
    cam = dict(hfov_deg=float(config.env.hfov_deg), camera_height=AgentConfig().camera_height, batch=64)
    rgb = ep.render_views(scenes, q["scene"], q["xy"], q["yaw"], q["pitch"], image_size=int(config.env.image_size), **cam)
    goal = ep.render_views(scenes, q["scene"], q["xy_g"], q["yaw_g"], q["pitch_g"],
                           image_size=int(config.store.image_size), **{**cam, "hfov_deg": GOAL_VIEW_HFOV_DEG})
    z_g = ep.goal_embeddings(experiment.load_vlm(config), goal)
    params, losses = ep.pretrain_localiser(acfg, rgb, z_g, q["pointgoal"], LOCALISE, progress=False)
    path = str(tmp_path_factory.mktemp("loc") / "localiser.npz")
    ep.save_encoder(path, params, ep.encoder_meta(acfg))
    return config, path, params, losses, rgb, z_g, q["pointgoal"]


def test_localiser_pretraining_fits_and_its_errors_match_a_loop(localiser_file):
    config, _, params, losses, rgb, z_g, target = localiser_file
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])   # from p_hat ~ 0 to better than that
    acfg = networks.agent_config(config.agent)
    constant = np.median(target, 0)
    got = ep.localisation_errors(acfg, params, rgb, z_g, target, constant, batch=48)
    pred = np.asarray(ep.LocaliserNet(acfg, LOCALISE.proj_dim).apply(params, jnp.asarray(rgb, jnp.float32), z_g))
    near = target[:, 0] < 1.0
    assert 0 < near.sum() < len(near)
    pairs = [(1.0 if a > b else 0.5 if a == b else 0.0) for a in -pred[near, 0] for b in -pred[~near, 0]]
    np.testing.assert_allclose(got["auc_near"], np.mean(pairs), rtol=1e-6)
    np.testing.assert_allclose(got["mse"], np.mean(np.sum((pred - target) ** 2, -1)), rtol=1e-5)
    np.testing.assert_allclose(got["mse_constant"], np.mean(np.sum((constant - target) ** 2, -1)), rtol=1e-6)


def test_the_agent_conditions_a_localiser_encoder_as_its_pretraining_did(localiser_file, tmp_path):
    """Started from the file, the agent's z_O of a frame and a goal embedding (through NavAgent,
    which scales z_G by agent.embed_norm) equals the pretrained encoder's on the same pair."""
    config, path, params, _, rgb, z_g, _ = localiser_file
    config = config.copy_and_resolve_references()
    config.encoder_init = path
    config_check.validate(config)
    ex = experiment.build(config, cache_dir=str(tmp_path))
    trainer = ppo.make_train(config, ex.env, ex.clip_fn)
    runner = training.initial_runner(trainer, config, jax.random.key(0), experiment.frozen_params(ex, config))
    acfg = networks.agent_config(config.agent)
    agent = networks.NavAgent(acfg)
    obs = networks.dummy_obs(acfg, 4, rgb.shape[1:3], z_g.shape[1], ex.clip.embed_dim)
    obs.update(rgb=jnp.asarray(rgb[None, :4], jnp.float32), goal=jnp.asarray(z_g[None, :4]))
    _, sown = agent.apply(runner.learner.params, obs, agent.initial_carry(4), mutable=["intermediates"])
    _, seen = ep.LocaliserNet(acfg, LOCALISE.proj_dim).apply(params, jnp.asarray(rgb[:4], jnp.float32),
                                                              jnp.asarray(z_g[:4]), capture_intermediates=True)
    want = seen["intermediates"]["encoder"]["__call__"][0]   # the encoder's output inside the pretraining net
    np.testing.assert_allclose(sown["intermediates"]["z_o"][0], want, rtol=1e-5, atol=1e-5)
    plain = networks.observation_encoder(acfg).apply({"params": params["params"]["encoder"]},
                                                     jnp.asarray(rgb[:4], jnp.float32), jnp.asarray(z_g[:4]))
    assert np.abs(np.asarray(plain) - np.asarray(want)).max() > 1e-3   # the scale of z_G matters here


def test_bad_localise_settings_and_files_are_named(localiser_file):
    _, path, _, _, rgb, z_g, target = localiser_file
    with pytest.raises(ValueError, match="objective = 'places' must be one of"):
        ep.PretrainSettings(objective="places")
    with pytest.raises(ValueError, match="radius_m = 0.0 must be in"):
        ep.PretrainSettings(objective="localise", radius_m=0.0)
    with pytest.raises(ValueError, match="needs agent.encoder_film = True"):
        ep.pretrain_localiser(networks.agent_config(get_config().agent), rgb, z_g, target, LOCALISE, progress=False)
    config = get_config()
    config.encoder_init = path
    with pytest.raises(ValueError, match="pretrained for agent.encoder_film = True, but this agent has False"):
        config_check.validate(config)


def test_an_encoder_goal_head_hands_the_agent_its_guess(localiser_file, tmp_path):
    """With agent.encoder_goal_head the pretraining's head is the encoder's own: the file keeps it,
    and the agent started from it reads z_O = [z, p_hat] with p_hat the pretraining net's guess."""
    config, _, _, _, rgb, z_g, target = localiser_file
    config = config.copy_and_resolve_references()
    config.agent.encoder_goal_head = 16
    acfg = networks.agent_config(config.agent)
    settings = ep.PretrainSettings(**{**LOCALISE.__dict__, "steps": 5})
    params, _ = ep.pretrain_localiser(acfg, rgb, z_g, target, settings, progress=False)
    assert set(params["params"]) == {"encoder"} and "goal_head_out" in params["params"]["encoder"]
    path = str(tmp_path / "head.npz")
    ep.save_encoder(path, params, ep.encoder_meta(acfg))
    config.encoder_init = path
    ex = experiment.build(config, cache_dir=str(tmp_path))
    runner = training.initial_runner(ppo.make_train(config, ex.env, ex.clip_fn), config, jax.random.key(0),
                                     experiment.frozen_params(ex, config))
    obs = networks.dummy_obs(acfg, 4, rgb.shape[1:3], z_g.shape[1], ex.clip.embed_dim)
    obs.update(rgb=jnp.asarray(rgb[None, :4], jnp.float32), goal=jnp.asarray(z_g[None, :4]))
    _, sown = networks.NavAgent(acfg).apply(runner.learner.params, obs, networks.NavAgent(acfg).initial_carry(4),
                                            mutable=["intermediates"])
    z_o = sown["intermediates"]["z_o"][0]
    assert z_o.shape == (4, config.agent.embed_dim + 3)
    p_hat = ep.LocaliserNet(acfg, 0).apply(params, jnp.asarray(rgb[:4], jnp.float32), jnp.asarray(z_g[:4]))
    np.testing.assert_allclose(z_o[:, -3:], p_hat, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="objective 'place' needs agent.encoder_goal_head = 0"):
        ep.pretrain(acfg, rgb, rgb, SETTINGS, progress=False)
    with pytest.raises(ValueError, match="agent.encoder_goal_head = 16: must be >= 0, and 0 unless encoder_film"):
        networks.agent_config({**config.agent, "encoder_film": False})
    config.encoder_init = ""
    with pytest.raises(ValueError, match="agent.encoder_goal_head = 16: the head's guess means something only once"):
        config_check.validate(config)
