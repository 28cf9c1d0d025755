"""What does an ImageNav agent know about where its goal is? Three probes of a run on its episodes.

  python scripts/goal_knowledge.py RUN [--episodes FILE] [--poses 24] [--fit-houses train:32:512]

1. The agent's own goal-position head (agent.pointgoal = 'aux'): rolled out on the episodes, how
   far its prediction of (rho, cos phi, sin phi) is from the truth, against the constant guess,
   and the AUC of -rho_pred (and of agent.pointgoal_near's logit) for steps within 1 m.
2. The frozen VLM's cue on the agent's own steps: the AUC with which cos(z_S, z_G), centred per
   episode, tells steps within 1 m of the goal from the others (0.5: no cue).
3. The same cue on camera poses drawn uniformly within 3 m of each goal view (--poses per
   episode), at the run's frame size and at 64 px, with the heading condition beside it; with
   agent.encoder_goal_head, also its guess's AUC on those poses through the agent's camera.
With --fit-houses, a localiser is also fitted on the agent's steps in those training houses (4
episodes each): a per-step MLP and a GRU over the episode, each reading (z_O, z_S, z_G, z_S * z_G,
previous action) and regressing the goal position with the aux loss's MSE; their val MSE is
printed beside the aux head's and the constant guess's.
5. With agent.encoder_goal_head, its frame-wise guess p_hat of the goal position on the agent's own
   steps, alone and gathered over the episode by dead reckoning (`integrated_guess`), against the
   aux head's and a constant guess: xy MSE and the AUC of -rho for steps within 1 m.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from envs.cli import cli  # noqa: E402
from psljax import results  # noqa: E402

NEAR_M = 1.0     # the ImageNav success distance


def rollout(run, prep, batch: int = 256) -> dict:
    """Per-step records (T, E, ...) of the run's policy on prep's episodes: z_o, z_s, goal,
    pointgoal, prev_action, first, valid (the episode still runs) and, with an aux head, aux (and
    near, the logit of agent.pointgoal_near)."""
    import jax
    import jax.numpy as jnp

    from psljax import evaluate, policy
    from psljax.clip import encode_image
    pol = policy.make_policy(run.agent_cfg, lambda p, rgb: encode_image(run.clip, p, rgb), store_z_o=True)
    env = evaluate.eval_env(prep.dataset, prep.settings)
    e = prep.dataset.num_episodes
    b = min(e, batch)

    @jax.jit
    def steps(params, s):
        def body(s, t):
            keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(s.key)
            action, carry, ex = pol.act(params, s.env.obs, s.carry, keys)
            rec = {k: ex["obs"][k] for k in ("z_o", "z_s", "goal", "first", "prev_action")}
            rec["pointgoal"] = s.env.obs["pointgoal"]
            rec["valid"] = s.env.done == 0
            return evaluate.Rollout(env.step_batch(s.env, action), carry, s.key), rec
        return jax.lax.scan(body, s, jnp.arange(prep.settings.max_steps))

    parts = []
    for i in range(0, e, b):
        idx = np.arange(i, min(i + b, e))
        pad = np.concatenate([idx, np.full(b - len(idx), idx[-1])]).astype(np.int32)
        states, keys = evaluate._start(env, jnp.asarray(pad), jax.random.key(0))
        _, rec = steps(run.params, evaluate.Rollout(states, pol.init_carry(b), keys))
        if run.agent_cfg.pointgoal == "aux":
            _, sown = pol.agent.apply(run.params[0], pol.inputs(rec), pol.agent.initial_carry(b), mutable=["intermediates"])
            rec["aux"] = sown["intermediates"]["pointgoal"][0]
            if run.agent_cfg.pointgoal_near:
                rec["near"] = sown["intermediates"]["near"][0]
        parts.append({k: np.asarray(v)[:, :len(idx)] for k, v in rec.items()})
    return {k: np.concatenate([p[k] for p in parts], 1) for k in parts[0]}


def unit(z):
    return z / np.linalg.norm(z, axis=-1, keepdims=True)


def centred_cos(z, goal, episode):
    """cos(z, goal) (N,) minus its mean over each episode's rows."""
    cos = (unit(z) * unit(goal)).sum(-1)
    mean = np.bincount(episode, cos) / np.maximum(np.bincount(episode), 1)
    return cos - mean[episode]


def position_errors(pred, true) -> dict:
    """Errors of predicted (rho, cos phi, sin phi) rows (N, 3) against the true ones, and the AUC of
    -rho_pred for the rows within NEAR_M (0.5 for a constant)."""
    from envs.physics import wrap_angle
    rho, phi = true[:, 0], np.arctan2(true[:, 2], true[:, 1])
    err = np.abs(wrap_angle(np.arctan2(pred[:, 2], pred[:, 1]) - phi))
    return {"mse": float(((pred - true) ** 2).sum(-1).mean()), "rho_mae": float(np.abs(pred[:, 0] - rho).mean()),
            "bearing_median_deg": float(np.degrees(np.median(err))),
            "near_accuracy": float(((pred[:, 0] < NEAR_M) == (rho < NEAR_M)).mean()),
            "auc_near": results.auc(-pred[:, 0], rho < NEAR_M)}


def goal_xy(p) -> np.ndarray:
    """(rho, cos phi, sin phi) rows (..., 3) as the goal's (x, y) (..., 2) in the agent's frame, m
    (x ahead, y to the left); the (cos, sin) part is normalised first."""
    n = np.maximum(np.hypot(p[..., 1], p[..., 2]), 1e-6)
    return p[..., :1] * np.stack([p[..., 1] / n, p[..., 2] / n], -1)


def dead_reckon(xy, action, agent) -> np.ndarray:
    """The goal's (x, y) (E, 2) in the agent's frame after its actions (E,), as envs.physics moves an
    agent that nothing blocks: MOVE_FORWARD takes it agent.forward_step ahead, TURN_LEFT/RIGHT turn
    it by +-agent.turn_deg, so the goal moves back or rotates by the opposite angle."""
    from envs.physics import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
    x = xy[:, 0] - agent.forward_step * (action == MOVE_FORWARD)
    th = np.radians(agent.turn_deg) * ((action == TURN_LEFT).astype(float) - (action == TURN_RIGHT))
    c, s = np.cos(th), np.sin(th)
    return np.stack([c * x + s * xy[:, 1], c * xy[:, 1] - s * x], -1)


def integrated_guess(p_hat, prev_action, first, alpha: float, agent) -> np.ndarray:
    """Frame-wise guesses p_hat (T, E, 3) gathered over each episode (T, E, 2 xy): b_t = (1 - alpha)
    * M(a_{t-1}) b_{t-1} + alpha * g_t, with M `dead_reckon` and g_t = goal_xy(p_hat_t); b restarts at
    g_t on an episode's first step."""
    g = goal_xy(p_hat)
    b = g.copy()
    for t in range(1, len(g)):
        fused = (1 - alpha) * dead_reckon(b[t - 1], prev_action[t], agent) + alpha * g[t]
        b[t] = np.where(first[t][:, None], g[t], fused)
    return b


def guess_errors(xy, truth_xy, near) -> dict:
    """xy MSE (m^2) of guesses (N, 2) and the AUC of -rho for the rows within NEAR_M (near, (N,))."""
    return {"xy_mse": float(((xy - truth_xy) ** 2).sum(-1).mean()),
            "auc_near": results.auc(-np.hypot(xy[:, 0], xy[:, 1]), near)}


def in_batches(f, n: int, batch: int) -> np.ndarray:
    """f(sel) over rows 0..n-1 in fixed batches of `batch` indices (the last padded with row n-1, so
    a jitted f compiles once), concatenated along the first axis without the padding."""
    out = [np.asarray(f(np.minimum(np.arange(i, i + batch), n - 1)))[: n - i] for i in range(0, n, batch)]
    return np.concatenate(out)


def frame_guess(run, prep, ep, xy, yaw, batch: int = 256) -> np.ndarray:
    """The encoder goal head's guess p_hat (N, 3) (agent.encoder_goal_head) on the frames of the
    agent's camera (prep.settings.camera, the run's frame size, pitch 0) at poses xy (N, 2) m, yaw
    (N,) rad, each read with the goal embedding of its episode ep (N,): one policy step from a
    fresh carry, the way `rollout` reads z_o."""
    import jax
    import jax.numpy as jnp

    from envs import render
    from envs.scene import stack_scenes
    from psljax import policy
    from psljax.clip import encode_image
    pol = policy.make_policy(run.agent_cfg, lambda p, rgb: encode_image(run.clip, p, rgb), store_z_o=True)
    packed = jax.tree.map(jnp.asarray, stack_scenes(prep.scenes))
    cam, house = prep.settings.camera, np.asarray(prep.dataset.source.episodes.house)
    goal = np.asarray(prep.dataset.source.goal)
    height = prep.settings.agent.camera_height

    @jax.jit
    def guess(params, idx, xy, yaw, goal):
        pos = jnp.concatenate([xy, jnp.full(xy.shape[:1] + (1,), height)], -1)
        rgb, depth = render.render_batch(packed, idx, pos, yaw, jnp.zeros_like(yaw), height=cam.height,
                                         width=cam.width, hfov_deg=cam.hfov_deg, max_depth=cam.max_depth)
        obs = {"rgb": render.to_uint8(rgb), "depth": depth[..., None], "goal": goal,
               "pointgoal": jnp.zeros(xy.shape[:1] + (3,))}
        _, _, ex = pol.act(params, obs, pol.init_carry(len(idx)), jax.random.key(0))
        return ex["obs"]["z_o"][:, -3:]
    return in_batches(lambda sel: guess(run.params, jnp.asarray(house[ep[sel]]), jnp.asarray(xy[sel], jnp.float32),
                                        jnp.asarray(yaw[sel], jnp.float32), jnp.asarray(goal[ep[sel]])),
                      len(ep), batch)


def uniform_pose_cue(run, prep, per_episode: int, sizes, seed: int = 0, first_guess=None) -> None:
    """Probe 3 (module docstring): prints the AUCs per frame size. With agent.encoder_goal_head, also
    the AUC of the head's -rho_hat on the same poses through the agent's own camera (`frame_guess`),
    checked first against first_guess (E, 3), the rollout's p_hat at each episode's start."""
    import jax
    import jax.numpy as jnp

    from envs import render
    from envs.config import AgentConfig
    from envs.geodesic import footprint_boxes, rect_distance
    from envs.physics import wrap_angle
    from envs.scene import stack_scenes
    from psljax.clip import encode_image
    ev = prep.dataset.source.episodes
    goal = np.asarray(prep.dataset.source.goal)
    house, gpos, gyaw = np.asarray(ev.house), np.asarray(ev.camera_position), np.asarray(ev.camera_yaw)
    hfov = float(np.asarray(ev.camera_hfov_deg)[0])
    agent, rng, rows = AgentConfig(), np.random.default_rng(seed), []
    for e in range(len(goal)):
        boxes, _ = footprint_boxes(prep.scenes[house[e]], agent.height)
        r = 3.0 * rng.uniform(size=4 * per_episode)
        a = rng.uniform(-np.pi, np.pi, r.size)
        xy = gpos[e, :2] + np.stack([r * np.cos(a), r * np.sin(a)], -1)
        free = rect_distance(xy, boxes).min(-1, initial=np.inf) > agent.radius + agent.clearance
        for x, d in list(zip(xy[free], r[free]))[:per_episode]:
            rows.append((e, x[0], x[1], rng.uniform(-np.pi, np.pi), d))
    rows = np.array(rows)
    ep = rows[:, 0].astype(int)
    packed = jax.tree.map(jnp.asarray, stack_scenes(prep.scenes))
    near = rows[:, 4] < NEAR_M
    same_heading = np.abs(wrap_angle(rows[:, 3] - gyaw[ep])) < np.radians(45)
    for size in sizes:
        @jax.jit
        def embed(idx, xy, yaw):
            pos = jnp.concatenate([xy, jnp.full(xy.shape[:1] + (1,), float(gpos[0, 2]))], -1)
            rgb, _ = render.render_batch(packed, idx, pos, yaw, jnp.zeros_like(yaw), height=size, width=size,
                                         hfov_deg=hfov)
            return encode_image(run.clip, run.clip.params["image"], rgb)
        z = in_batches(lambda sel: embed(jnp.asarray(house[ep[sel]]), jnp.asarray(rows[sel, 1:3], jnp.float32),
                                         jnp.asarray(rows[sel, 3], jnp.float32)), len(rows), 512)
        cc = centred_cos(z, goal[ep], ep)
        print(f"  {size} px, {len(rows)} poses: AUC within {NEAR_M:g} m {results.auc(cc, near):.3f}; "
              f"within {NEAR_M:g} m and heading within 45 deg of the goal view's "
              f"{results.auc(cc, near & same_heading):.3f}")
    if run.agent_cfg.encoder_goal_head:
        starts = np.arange(len(goal))
        at_start = frame_guess(run, prep, starts, np.asarray(ev.start_xy), np.asarray(ev.start_yaw))
        np.testing.assert_allclose(at_start, first_guess, atol=1e-3)   # the rollout's own reading of its frames
        p_hat = frame_guess(run, prep, ep, rows[:, 1:3], rows[:, 3])
        print(f"  the encoder's goal head, agent camera: AUC within {NEAR_M:g} m of -rho_hat "
              f"{results.auc(-p_hat[:, 0], near):.3f}; with the heading condition "
              f"{results.auc(-p_hat[:, 0], near & same_heading):.3f}")


def localiser_features(d: dict) -> np.ndarray:
    """(T, E, F) per-step inputs of the fitted localisers."""
    zs, g = unit(d["z_s"]), unit(d["goal"])
    prev = np.eye(7, dtype=np.float32)[np.where(d["first"], 6, d["prev_action"])]
    return np.concatenate([d["z_o"], zs, g, zs * g * np.sqrt(g.shape[-1]), prev], -1).astype(np.float32)


def fit_localisers(train: dict, val: dict, steps: int = 3000, seed: int = 0) -> dict:
    """Val MSE {mlp, gru} of localisers fitted on `train` steps (module docstring)."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import optax
    xt, xv = localiser_features(train), localiser_features(val)
    mu, sd = xt.reshape(-1, xt.shape[-1]).mean(0), xt.reshape(-1, xt.shape[-1]).std(0) + 1e-3
    xt, xv = (xt - mu) / sd, (xv - mu) / sd
    out = {}
    for kind in ("mlp", "gru"):
        class Localiser(nn.Module):
            @nn.compact
            def __call__(self, x):  # (T, B, F) -> (T, B, 3)
                h = nn.relu(nn.Dense(256)(nn.relu(nn.Dense(256)(x))))
                if kind == "gru":
                    cell = nn.scan(nn.GRUCell, variable_broadcast="params", split_rngs={"params": False})(features=256)
                    _, h = cell(jnp.zeros(x.shape[1:2] + (256,)), h)
                return nn.Dense(3)(h)
        net = Localiser()
        params = net.init(jax.random.key(seed), xt[:, :2])
        opt = optax.adamw(1e-3, weight_decay=1e-4)

        def loss(p, x, y, m):
            return (((net.apply(p, x) - y) ** 2).sum(-1) * m).sum() / m.sum()

        @jax.jit
        def step(p, s, x, y, m):
            g = jax.grad(loss)(p, x, y, m)
            u, s = opt.update(g, s, p)
            return optax.apply_updates(p, u), s

        state, rng = opt.init(params), np.random.default_rng(seed)
        for _ in range(steps):
            j = rng.integers(0, xt.shape[1], 64)
            params, state = step(params, state, xt[:, j], train["pointgoal"][:, j], train["valid"][:, j].astype(np.float32))
        v = val["valid"]
        out[kind] = position_errors(np.asarray(net.apply(params, xv))[v], val["pointgoal"][v])
    return out


@cli
def main(argv=None):
    from psljax import evaluate, policy
    from psljax.config_check import parse_houses
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--episodes", default=None, help="ImageNav episode dataset (default: eval.py's)")
    p.add_argument("--poses", type=int, default=24, help="uniform poses per episode for probe 3 (0: skip)")
    p.add_argument("--fit-houses", default=None, help="training houses (env.houses form) for the fitted localisers")
    args = p.parse_args(argv)
    if args.poses < 0:
        p.error(f"--poses {args.poses}: must be >= 0")
    if args.fit_houses:
        try:
            parse_houses(args.fit_houses)  # a bad spec fails here, before any rollout
        except ValueError as err:
            p.error(f"--fit-houses: {err}")
    run = policy.load_policy(args.run, evaluate.resolve_checkpoint(args.run, "latest"))
    prep = evaluate.prepare(run, "imagenav", episodes_path=args.episodes)
    d = rollout(run, prep)
    v = d["valid"]
    truth = d["pointgoal"][v]
    print(f"{args.run}: {v.sum()} steps of {v.shape[1]} episodes")
    const = np.broadcast_to(np.median(truth, 0), truth.shape)
    print(f"1. constant guess: {position_errors(const, truth)}")
    if "aux" in d:
        print(f"   aux head:       {position_errors(d['aux'][v], truth)}")
    if "near" in d:
        print(f"   near head: AUC within {NEAR_M:g} m {results.auc(d['near'][v], truth[:, 0] < NEAR_M):.3f}")
    ep = np.broadcast_to(np.arange(v.shape[1]), v.shape)[v]
    cc = centred_cos(d["z_s"][v], d["goal"][v], ep)
    print(f"2. AUC of cos(z_S, z_G), centred per episode, for the agent's steps within {NEAR_M:g} m: "
          f"{results.auc(cc, truth[:, 0] < NEAR_M):.3f} ({(truth[:, 0] < NEAR_M).mean():.1%} of its steps)")
    if run.agent_cfg.encoder_goal_head:
        print("5. the encoder's goal head on the agent's steps, xy error and AUC within 1 m:")
        tv, near = goal_xy(truth), truth[:, 0] < NEAR_M
        const_xy = np.broadcast_to(np.median(tv, 0), tv.shape)
        rows = [("constant", const_xy), ("p_hat per frame", goal_xy(d["z_o"][..., -3:])[v])]
        rows += [("aux head", goal_xy(d["aux"])[v])] if "aux" in d else []
        rows += [(f"p_hat gathered, alpha {a:g}",
                  integrated_guess(d["z_o"][..., -3:], d["prev_action"], d["first"], a, prep.settings.agent)[v])
                 for a in (0.5, 0.2, 0.1)]
        for name, xy in rows:
            print(f"   {name}: {guess_errors(xy, tv, near)}")
    if args.poses:
        print("3. the same cue on uniform poses within 3 m of the goal views:")
        uniform_pose_cue(run, prep, args.poses, sorted({int(run.config.env.image_size), 64}),
                         first_guess=d["z_o"][0, :, -3:])
    if args.fit_houses:
        seeds = parse_houses(args.fit_houses)
        path = os.path.join(args.run, "eval", "datasets", "imagenav", f"fit-{args.fit_houses.replace(':', '_')}.json.gz")
        if not os.path.exists(path):
            evaluate.write_episodes(path, "imagenav", run.config, seeds, 4 * len(seeds))
        train = rollout(run, evaluate.prepare(run, "imagenav", episodes_path=path))
        print(f"4. localisers fitted on {train['valid'].sum()} steps in {len(seeds)} houses, on the val steps:")
        for kind, errs in fit_localisers(train, d).items():
            print(f"   {kind}: {errs}")


if __name__ == "__main__":
    main()
