"""NavAgent (all four kinds), ResNet presets, Sobel, recurrent resets and observation augmentation."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
import torch
import torchvision.transforms.functional as TF

from psljax import augment, networks

T, B, HW, D = 5, 3, 16, 12
SMALL = dict(encoder_width=8, encoder_groups=4, encoder_size=16, embed_dim=16, spm_hidden=(24,), spm_out=20,
             action_embed=8, core_hidden=16)


def make_obs(cfg, key, t=T, b=B):
    ks = jax.random.split(key, 7)
    obs = {"prev_action": jax.random.randint(ks[0], (t, b), 0, networks.N_ACTIONS),
           "first": jax.random.bernoulli(ks[1], 0.3, (t, b)).at[0].set(True)}
    full = {"rgb": jax.random.uniform(ks[2], (t, b, HW, HW, 3)), "goal_rgb": jax.random.uniform(ks[3], (t, b, HW, HW, 3)),
            "goal": jax.random.normal(ks[4], (t, b, D)), "z_s": jax.random.normal(ks[5], (t, b, D)),
            "pointgoal": jax.random.normal(ks[6], (t, b, 3))}
    obs.update({k: full[k] for k in cfg.inputs})
    return obs


@pytest.fixture(scope="module")
def psl():
    cfg = networks.NetworkConfig(kind="psl", core="lstm", **SMALL)
    agent = networks.NavAgent(cfg)
    obs = make_obs(cfg, jax.random.key(1))
    params = jax.jit(networks.init_params, static_argnums=0)(agent, jax.random.key(0), obs, agent.initial_carry(B))
    return cfg, agent, jax.jit(agent.apply), params, obs


def test_sequence_equals_step_by_step(psl):
    """One call over T steps == T calls of one step threading the carry (the rollout's path)."""
    _, agent, apply, params, obs = psl
    _, logits, value = apply(params, obs, agent.initial_carry(B))
    carry = agent.initial_carry(B)
    for t in range(T):
        carry, lt, vt = apply(params, jax.tree.map(lambda a: a[t:t + 1], obs), carry)
        np.testing.assert_allclose(lt[0], logits[t], atol=1e-5)
        np.testing.assert_allclose(vt[0], value[t], atol=1e-5)


def test_first_resets_state_and_previous_action(psl):
    """Where first[t, b], outputs from t on equal a fresh run started at t with zero state, whatever
    came before and whatever prev_action says at t (the start token replaces it)."""
    _, agent, apply, params, obs = psl
    obs = dict(obs, first=jnp.zeros((T, B), bool).at[0].set(True).at[2, 1].set(True))
    garbage = jax.tree.map(lambda h: h + 3.0, agent.initial_carry(B))
    _, logits, value = apply(params, obs, garbage)
    fresh = jax.tree.map(lambda a: a[2:], obs)
    fresh["prev_action"] = fresh["prev_action"].at[0].set((obs["prev_action"][2] + 1) % networks.N_ACTIONS)
    _, l2, v2 = apply(params, fresh, agent.initial_carry(B))
    np.testing.assert_allclose(logits[2:, 1], l2[:, 1], atol=1e-5)
    np.testing.assert_allclose(value[2:, 1], v2[:, 1], atol=1e-5)
    # env 0 is not reset at t=2: its history matters
    assert not np.allclose(logits[2:, 0], l2[:, 0], atol=1e-4)


def test_envs_are_independent(psl):
    """GroupNorm (no batch statistics): env b's outputs do not depend on the other envs."""
    _, agent, apply, params, obs = psl
    _, logits, _ = apply(params, obs, agent.initial_carry(B))
    one = jax.tree.map(lambda a: a[:, 1:2], obs)
    _, l1, _ = apply(params, one, agent.initial_carry(1))
    np.testing.assert_allclose(l1[:, 0], logits[:, 1], atol=1e-5)


@pytest.mark.parametrize("kind", networks.AGENT_KINDS)
def test_kinds_read_exactly_their_inputs(kind):
    """Each kind's outputs move with the inputs it should read and ignore the others."""
    cfg = networks.NetworkConfig(kind=kind, core="gru" if kind == "zson" else "lstm", **SMALL)
    agent = networks.NavAgent(cfg)
    full = make_obs(dataclasses.replace(cfg, kind="psl"), jax.random.key(2))
    full["goal_rgb"] = jax.random.uniform(jax.random.key(3), full["rgb"].shape)
    params = jax.jit(networks.init_params, static_argnums=0)(agent, jax.random.key(0), full, agent.initial_carry(B))
    apply = jax.jit(agent.apply)
    base = apply(params, full, agent.initial_carry(B))[1]
    for k in ("rgb", "z_s", "goal", "goal_rgb"):
        moved = apply(params, dict(full, **{k: full[k] * 0.5 + 0.2}), agent.initial_carry(B))[1]
        assert (not np.allclose(moved, base, atol=1e-6)) == (k in cfg.inputs), (kind, k)
    names = set(params["params"])
    assert ("spm" in names) == (kind == "psl")
    assert ("encoder" in names) == (kind != "semantic_only")
    assert ("goal_encoder" in names) == (kind == "layout_only")


@pytest.mark.parametrize("kind", ["psl", "zson"])
def test_early_fusion_stacks_the_goal_image_on_the_observation(kind):
    """agent.goal_fusion = 'early': the encoder's first conv reads 6 channels, rgb then goal_rgb;
    the goal image moves the outputs; a grey goal image (zero after normalisation) gives the late
    agent whose stem is the rgb half of that conv; kinds without an observation encoder refuse it."""
    cfg = networks.NetworkConfig(kind=kind, core="gru", goal_fusion="early", **SMALL)
    assert "goal_rgb" in cfg.inputs
    agent = networks.NavAgent(cfg)
    obs = make_obs(cfg, jax.random.key(4))
    params = jax.jit(networks.init_params, static_argnums=0)(agent, jax.random.key(0), obs, agent.initial_carry(B))
    apply = jax.jit(agent.apply)
    stem = [k for k in params["params"]["encoder"]["ResNet_0"] if "Conv" in k][0]
    kernel = params["params"]["encoder"]["ResNet_0"][stem]["kernel"]
    assert kernel.shape[2] == 6
    base = apply(params, obs, agent.initial_carry(B))[1]
    moved = apply(params, dict(obs, goal_rgb=obs["goal_rgb"] * 0.5 + 0.2), agent.initial_carry(B))[1]
    assert not np.allclose(moved, base, atol=1e-6)
    # Normalisation maps each channel x to (x - 0.5) / 0.25: a goal image of 0.5 everywhere feeds
    # zeros, so with any kernel the goal half adds nothing; the late agent with the rgb half of
    # the kernel must then give the same outputs.
    late_cfg = dataclasses.replace(cfg, goal_fusion="late")
    late = jax.tree.map(lambda a: a, params)
    late["params"]["encoder"]["ResNet_0"][stem]["kernel"] = kernel[:, :, :3]
    grey = dict(obs, goal_rgb=jnp.full_like(obs["goal_rgb"], 0.5))
    np.testing.assert_allclose(apply(params, grey, agent.initial_carry(B))[1],
                               jax.jit(networks.NavAgent(late_cfg).apply)(late, {k: v for k, v in obs.items() if k != "goal_rgb"},
                                                                          agent.initial_carry(B))[1], atol=1e-5)
    with pytest.raises(ValueError, match="agent.goal_fusion"):
        networks.NetworkConfig(kind="semantic_only", goal_fusion="early")
    with pytest.raises(ValueError, match="agent.goal_fusion"):
        networks.NetworkConfig(goal_fusion="mid")


@pytest.mark.parametrize("kind", ["psl", "zson"])
def test_siamese_fusion_encodes_the_goal_image_with_the_same_encoder(kind):
    """agent.goal_fusion = 'siamese': no second encoder (the goal image goes through the very
    params of the observation's), the core reads 2 x embed_dim more inputs, z_O(goal) and
    z_O(obs) * z_O(goal), and the goal image moves the outputs."""
    cfg = networks.NetworkConfig(kind=kind, core="gru", goal_fusion="siamese", **SMALL)
    late_cfg = dataclasses.replace(cfg, goal_fusion="late")
    assert "goal_rgb" in cfg.inputs and "goal_rgb" not in late_cfg.inputs
    init = jax.jit(networks.init_params, static_argnums=0)
    agent, late = networks.NavAgent(cfg), networks.NavAgent(late_cfg)
    obs = make_obs(cfg, jax.random.key(5))
    params = init(agent, jax.random.key(0), obs, agent.initial_carry(B))
    late_params = init(late, jax.random.key(0), make_obs(late_cfg, jax.random.key(5)), late.initial_carry(B))
    assert jax.tree.structure(params["params"]["encoder"]) == jax.tree.structure(late_params["params"]["encoder"])
    assert sorted(params["params"]) == sorted(late_params["params"])
    width = lambda p: sum(x.shape[0] for x in jax.tree.leaves(p["params"]["core"]) if x.ndim == 2)  # noqa: E731
    assert width(params) - width(late_params) == 3 * 2 * SMALL["embed_dim"]  # a GRU's 3 input kernels
    apply = jax.jit(agent.apply)
    base = apply(params, obs, agent.initial_carry(B))[1]
    moved = apply(params, dict(obs, goal_rgb=obs["goal_rgb"][:, ::-1]), agent.initial_carry(B))[1]
    assert not np.allclose(moved, base, atol=1e-6)


@pytest.mark.parametrize("kind", networks.OBSERVATION_ENCODER_KINDS)
def test_a_stored_encoder_output_stands_in_for_the_frame(kind):
    """The encoder's output z_o, sown from one call and given back in place of rgb (what a frozen
    encoder's rollout stores), gives the same logits and values without the frame."""
    cfg = networks.NetworkConfig(kind=kind, core="gru", **SMALL)
    agent = networks.NavAgent(cfg)
    obs = make_obs(cfg, jax.random.key(6))
    params = networks.init_params(agent, jax.random.key(0), obs, agent.initial_carry(B))
    (_, logits, value), sown = agent.apply(params, obs, agent.initial_carry(B), mutable=["intermediates"])
    z_o = sown["intermediates"]["z_o"][0].reshape(T, B, -1)
    chex.assert_shape(z_o, (T, B, cfg.embed_dim))
    stored = dict({k: v for k, v in obs.items() if k != "rgb"}, z_o=z_o)
    _, logits_z, value_z = agent.apply(params, stored, agent.initial_carry(B))
    np.testing.assert_allclose(logits_z, logits, atol=1e-6)
    np.testing.assert_allclose(value_z, value, atol=1e-6)
    moved = agent.apply(params, dict(stored, z_o=z_o + 1.0), agent.initial_carry(B))[1]
    assert not np.allclose(moved, logits, atol=1e-6)  # the agent reads the stored z_o


@pytest.mark.parametrize("pointgoal", networks.POINTGOALS)
def test_pointgoal_oracle_reads_it_and_aux_only_predicts_it(pointgoal):
    """'oracle': the policy moves with obs['pointgoal']; 'aux': it does not, and a linear head on
    the core output sows its prediction (T, B, 3); 'none' reads nothing and sows no prediction."""
    cfg = networks.NetworkConfig(kind="psl", core="gru", pointgoal=pointgoal, **SMALL)
    assert ("pointgoal" in cfg.inputs) == (pointgoal != "none")
    agent = networks.NavAgent(cfg)
    obs = make_obs(dataclasses.replace(cfg, pointgoal="oracle"), jax.random.key(5))
    params = networks.init_params(agent, jax.random.key(0), obs, agent.initial_carry(B))
    assert set(params) == {"params"} and ("pointgoal_head" in params["params"]) == (pointgoal == "aux")
    (carry, logits, _), sown = agent.apply(params, obs, agent.initial_carry(B), mutable=["intermediates"])
    moved = agent.apply(params, dict(obs, pointgoal=obs["pointgoal"] + 1.0), agent.initial_carry(B))[1]
    assert (not np.allclose(moved, logits, atol=1e-6)) == (pointgoal == "oracle")
    if pointgoal == "aux":
        # The head reads the core output: the last GRU layer's h_t after step t.
        head, pred = params["params"]["pointgoal_head"], sown["intermediates"]["pointgoal"][0]
        chex.assert_shape(pred, (T, B, 3))
        h = agent.initial_carry(B)
        for t in range(T):
            h = agent.apply(params, jax.tree.map(lambda a: a[t:t + 1], obs), h)[0]
            np.testing.assert_allclose(pred[t], h[-1] @ head["kernel"] + head["bias"], atol=1e-5)
    else:
        assert "pointgoal" not in sown["intermediates"]
    with pytest.raises(ValueError, match="agent.pointgoal"):
        networks.NetworkConfig(pointgoal="gps")
    with pytest.raises(ValueError, match="agent.pointgoal_near = True: must be false unless pointgoal is 'aux'"):
        networks.NetworkConfig(pointgoal=pointgoal if pointgoal != "aux" else "none", pointgoal_near=True)


def test_spm_and_core_shapes_follow_config():
    cfg = networks.NetworkConfig(kind="psl", **dict(SMALL, spm_hidden=(32, 24), spm_out=10, core_layers=3))
    agent = networks.NavAgent(cfg)
    obs = make_obs(cfg, jax.random.key(4), t=1)
    params = jax.eval_shape(agent.init, jax.random.key(0), obs, agent.initial_carry(B))["params"]
    spm = params["spm"]
    chex.assert_shape(spm["Dense_0"]["kernel"], (2 * D, 32))
    chex.assert_shape(spm["Dense_2"]["kernel"], (24, 10))
    assert set(params["core"]) == {"layer0", "layer1", "layer2"}
    chex.assert_shape(params["prev_action"]["embedding"], (networks.N_ACTIONS + 1, 8))


def test_four_actions_drop_the_look_actions():
    """agent.num_actions 4: logits over STOP, FORWARD, LEFT, RIGHT only (so a sampled action is
    never LOOK_UP / LOOK_DOWN), start token 4; the six-action agent keeps the paper's set."""
    for n in (4, networks.N_ACTIONS):
        cfg = networks.NetworkConfig(kind="psl", num_actions=n, **SMALL)
        agent = networks.NavAgent(cfg)
        obs = make_obs(cfg, jax.random.key(5))
        obs["prev_action"] = obs["prev_action"] % n
        params = jax.eval_shape(agent.init, jax.random.key(0), obs, agent.initial_carry(B))
        _, logits, value = jax.eval_shape(agent.apply, params, obs, agent.initial_carry(B))
        chex.assert_shape(logits, (T, B, n))
        chex.assert_shape(value, (T, B))
        chex.assert_shape(params["params"]["prev_action"]["embedding"], (n + 1, 8))
    with pytest.raises(ValueError, match="agent.num_actions = 5"):
        networks.NetworkConfig(num_actions=5)


@pytest.mark.parametrize("arch,dim", [("resnet9", 8 * 8), ("resnet18", 8 * 8), ("resnet50", 4 * 8 * 8)])
def test_resnet_presets(arch, dim):
    net = networks.RESNETS[arch](width=8, groups=4)
    x = jax.ShapeDtypeStruct((2, 32, 32, 3), jnp.float32)
    params = jax.eval_shape(net.init, jax.random.key(1), x)  # shapes only: no compilation
    chex.assert_shape(jax.eval_shape(net.apply, params, x), (2, 1, 1, dim))  # the last stage's map (32 px / 32)
    n_conv = sum(1 for leaf in jax.tree.leaves(params) if leaf.ndim == 4)
    # stem + 2 (3 for bottlenecks) per block + a projection where width or stride changes
    assert n_conv == {"resnet9": 1 + 8 + 3, "resnet18": 1 + 16 + 3, "resnet50": 1 + 48 + 4}[arch]


@pytest.mark.parametrize("size", [32, 64, 128])
def test_spatial_encoder_keeps_the_map(size):
    """pool='spatial' (habitat's ResNetEncoder): the compressed map flattened holds about 2048 values
    and feeds a Linear with no activation; pool='gap' averages the map away."""
    x = jax.ShapeDtypeStruct((2, size, size, 3), jnp.float32)
    for pool in networks.ENCODER_POOLS:
        enc = networks.ObservationEncoder("resnet9", 8, 4, size, 128, pool)
        params = jax.eval_shape(enc.init, jax.random.key(0), x)["params"]
        chex.assert_shape(jax.eval_shape(enc.apply, {"params": params}, x), (2, 128))
        dense = [k for k in params if k.startswith("Dense")]
        fan_in = params[dense[0]]["kernel"].shape[0]
        if pool == "gap":
            assert fan_in == 64 and "compression" not in params
        else:
            h = max(size // 32, 1)
            assert fan_in == h * h * params["compression"]["kernel"].shape[-1] and 1024 <= fan_in <= 4096
    out = networks.ObservationEncoder("resnet9", 8, 4, 32, 16, "spatial").init_with_output(
        jax.random.key(0), -jnp.ones((1, 32, 32, 3)))[0]
    assert float(jnp.min(out)) < 0  # no ReLU after the layout Linear (PSL)


def test_film_encoder_conditions_every_stage_on_the_goal():
    """agent.encoder_film: after each ResNet stage x * (1 + gamma) + beta with [gamma, beta] = c W + b
    (NumPy on the captured stage maps); zero at initialisation, so the stages start unconditioned;
    the goal then moves z_O, and kinds without a goal embedding refuse it."""
    enc = networks.ObservationEncoder("resnet9", 8, 4, 32, 16)
    rgb, goal = jax.random.uniform(jax.random.key(0), (2, 32, 32, 3)), jax.random.normal(jax.random.key(1), (2, D))
    params = jax.jit(enc.init)(jax.random.key(2), rgb, goal)["params"]
    films = [k for k in params["ResNet_0"] if k.startswith("film")]
    assert films == [f"film{i}" for i in range(4)]
    run = jax.jit(lambda p, c: enc.apply({"params": p}, rgb, c, capture_intermediates=True))

    def stages(p, c):
        out, inter = run(p, c)
        maps = inter["intermediates"]["ResNet_0"]
        return out, [(maps[f"BasicBlock_{i}"]["__call__"][0], maps[f"film{i}"]["__call__"][0]) for i in range(4)]

    for block, film in stages(params, goal)[1]:
        np.testing.assert_array_equal(film, block)
    rng = np.random.default_rng(0)
    for k in films:
        a = params["ResNet_0"][k]["affine"]
        params["ResNet_0"][k]["affine"] = {n: jnp.asarray(rng.normal(size=v.shape) * 0.1, jnp.float32) for n, v in a.items()}
    out, maps = stages(params, goal)
    for k, (block, film) in zip(films, maps):
        a = params["ResNet_0"][k]["affine"]
        gb = np.asarray(goal) @ np.asarray(a["kernel"]) + np.asarray(a["bias"])
        gamma, beta = np.split(gb, 2, axis=-1)
        np.testing.assert_allclose(film, np.asarray(block) * (1 + gamma[:, None, None]) + beta[:, None, None],
                                   rtol=1e-5, atol=1e-5)
    assert not np.allclose(stages(params, goal + 1.0)[0], out, atol=1e-4)
    cfg = networks.NetworkConfig(kind="psl", core="gru", encoder_film=True, **SMALL)
    agent = networks.NavAgent(cfg)
    obs = make_obs(cfg, jax.random.key(3))
    assert "film0" in jax.eval_shape(agent.init, jax.random.key(0), obs, agent.initial_carry(B))["params"]["encoder"]["ResNet_0"]
    with pytest.raises(ValueError, match="agent.encoder_film"):
        networks.NetworkConfig(kind="semantic_only", encoder_film=True)


@pytest.mark.parametrize("kind", ["psl", "semantic_only", "zson"])
def test_rms_embed_norm_rescales_the_clip_embeddings(kind):
    """agent.embed_norm = 'rms': the agent reads z sqrt(D) / |z| for z_S and z_G (NumPy), i.e. the
    'raw' agent with the same parameters fed those inputs; the scale of z_S then no longer matters."""
    cfg = networks.NetworkConfig(kind=kind, core="gru", **SMALL)
    obs = make_obs(cfg, jax.random.key(6))
    raw, rms = networks.NavAgent(cfg), networks.NavAgent(dataclasses.replace(cfg, embed_norm="rms"))
    params = networks.init_params(raw, jax.random.key(0), obs, raw.initial_carry(B))
    rescaled = {k: (v * np.sqrt(D) / np.linalg.norm(v, axis=-1, keepdims=True) if k in ("z_s", "goal") else v)
                for k, v in obs.items()}
    want = raw.apply(params, rescaled, raw.initial_carry(B))[1]
    got = rms.apply(params, obs, rms.initial_carry(B))[1]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert not np.allclose(raw.apply(params, obs, raw.initial_carry(B))[1], got, atol=1e-4)
    if "z_s" in obs:
        np.testing.assert_allclose(rms.apply(params, dict(obs, z_s=obs["z_s"] * 13.0), rms.initial_carry(B))[1], got,
                                   rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="agent.embed_norm"):
        networks.NetworkConfig(embed_norm="l2")


def test_goal_cosine_feeds_the_core_the_cosine_of_z_s_and_z_g():
    """agent.goal_cosine: with the SPM zeroed, z_S reaches the logits only through cos(z_S, z_G): a
    z_S of another length or another direction at the same cosine to z_G (built in NumPy) gives the
    same logits, another cosine other logits; without the option z_S does not reach them at all.
    Kinds without z_S refuse it."""
    rng = np.random.default_rng(0)
    z, g = rng.normal(size=(T, B, D)), rng.normal(size=(T, B, D))
    gh = g / np.linalg.norm(g, axis=-1, keepdims=True)
    ortho = rng.normal(size=(T, B, D))
    ortho -= np.sum(ortho * gh, -1, keepdims=True) * gh          # a direction orthogonal to z_G
    ortho /= np.linalg.norm(ortho, axis=-1, keepdims=True)
    zh = z / np.linalg.norm(z, axis=-1, keepdims=True)
    cos = np.sum(zh * gh, -1, keepdims=True)
    same = 2.5 * (cos * gh + np.sqrt(1 - cos ** 2) * ortho)      # same cosine, other direction and length
    other = 0.3 * gh + np.sqrt(1 - 0.3 ** 2) * ortho             # cosine 0.3
    for goal_cosine in (True, False):
        cfg = networks.NetworkConfig(kind="psl", core="gru", goal_cosine=goal_cosine, **SMALL)
        agent = networks.NavAgent(cfg)
        obs = dict(make_obs(cfg, jax.random.key(7)), z_s=jnp.asarray(z, jnp.float32), goal=jnp.asarray(g, jnp.float32))
        params = networks.init_params(agent, jax.random.key(0), obs, agent.initial_carry(B))
        params["params"]["spm"] = jax.tree.map(jnp.zeros_like, params["params"]["spm"])
        logits = jax.jit(lambda zs: agent.apply(params, dict(obs, z_s=jnp.asarray(zs, jnp.float32)),
                                                agent.initial_carry(B))[1])
        base = logits(z)
        np.testing.assert_allclose(logits(same), base, atol=1e-5)
        assert np.allclose(logits(other), base, atol=1e-5) != goal_cosine
    with pytest.raises(ValueError, match="agent.goal_cosine"):
        networks.NetworkConfig(kind="zson", goal_cosine=True)


def test_sobel_matches_scipy():
    rgb = np.random.default_rng(0).uniform(size=(2, 9, 11, 3)).astype(np.float32)
    gray = rgb.mean(-1)
    gx = np.stack([scipy.ndimage.sobel(g, axis=1, mode="nearest") for g in gray])
    gy = np.stack([scipy.ndimage.sobel(g, axis=0, mode="nearest") for g in gray])
    np.testing.assert_allclose(networks.sobel(jnp.asarray(rgb))[..., 0], np.hypot(gx, gy), atol=1e-4)


def test_bad_agent_config_names_the_field():
    with pytest.raises(ValueError, match="agent.kind"):
        networks.NetworkConfig(kind="nope")
    with pytest.raises(ValueError, match="agent: unknown keys \\['coer'\\]"):
        networks.agent_config({"coer": "gru"})
    with pytest.raises(ValueError, match="agent.encoder_width"):
        networks.NetworkConfig(encoder_width=12, encoder_groups=8)


# ----------------------------------------------------------------------------- augmentation
def test_adjust_matches_torchvision():
    rgb = np.random.default_rng(1).uniform(size=(10, 12, 3)).astype(np.float32)
    b, c, s = 1.2, 0.75, 1.3
    t = torch.from_numpy(rgb).permute(2, 0, 1)
    ref = TF.adjust_saturation(TF.adjust_contrast(TF.adjust_brightness(t, b), c), s).permute(1, 2, 0).numpy()
    np.testing.assert_allclose(augment.adjust(jnp.asarray(rgb), b, c, s), ref, atol=1e-5)


def test_random_shift_is_a_crop_of_the_edge_padded_frame():
    img = np.random.default_rng(2).uniform(size=(8, 8, 3)).astype(np.float32)
    padded = np.pad(img, ((4, 4), (4, 4), (0, 0)), mode="edge")
    offsets = set()
    for i in range(12):
        out = np.asarray(augment.random_shift(jax.random.key(i), jnp.asarray(img), 4))
        hits = [(dy, dx) for dy in range(9) for dx in range(9) if np.array_equal(out, padded[dy:dy + 8, dx:dx + 8])]
        assert len(hits) == 1
        offsets.add(hits[0])
    assert len(offsets) > 6


def test_augment_uses_one_key_per_frame():
    frames = jax.random.uniform(jax.random.key(0), (2, 3, 8, 8, 3))
    keys = jax.random.split(jax.random.key(1), (2, 3))
    out = augment.augment(keys, frames)
    chex.assert_equal_shape([out, frames])
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    single = augment.augment(keys[1, 2][None], frames[1, 2][None])[0]
    np.testing.assert_allclose(out[1, 2], single, atol=1e-6)
    np.testing.assert_array_equal(augment.augment(keys, frames, jitter=0.0, pad=0), frames)
