"""psljax.evaluate / eval.py on a tiny run: one real 2-room val house, 4-episode datasets of every
task, the tiny recipe's agent with freshly initialised params saved as orbax checkpoints in
train.py's layout (learner.params of the training state, config.json beside), a random support bank.

The batch evaluator is checked against a one-episode-at-a-time Python loop written here (single
renders, one move_agent per step, NumPy geodesic lookups and habitat's metric formulas)."""
import gzip
import json
import os
import shutil

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eval as eval_cli
from configs.tiny import get_config
from conftest import damage_checkpoint
from envs import episodes, geodesic, physics, render
from envs.config import TaskConfig
from envs.physics import MOVE_FORWARD, STOP
from envs.scene import generate_house, house_seeds
from psljax import checkpoint, experiment, goals, networks, sweep
from psljax import evaluate as ev
from psljax import policy as policy_lib
from psljax import support_bank as sb
from psljax.config_check import parse_houses

MAX_STEPS = 8
NUM_ENVS = 3  # 4 episodes in 3 slots: the first slot to finish runs the fourth; most rollouts here have this shape


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """4-episode imagenav / objectnav / instancenav datasets in one 2-room val house."""
    root = tmp_path_factory.mktemp("datasets")
    scenes = [generate_house(s, num_rooms=2) for s in house_seeds("val", 1)]
    for kind in ("imagenav", "objectnav", "instancenav"):
        d = episodes.generate_dataset(kind, scenes, 4, 0, TaskConfig(min_geodesic=0.5, max_geodesic=2.5))
        episodes.write_dataset(str(root / kind / "val.json.gz"), d)
        os.makedirs(root / kind / "scenes")
        for s in scenes:
            (root / kind / "scenes" / f"{s.seed}.json").write_text(s.to_json())
    return root


def save_run(path, config, seeds=(1, 2)):
    """A run dir: config.json and checkpoints `seeds` (update numbers) of freshly initialised params
    beside an env-state array (train.py's checkpoints hold every env's state too)."""
    clip = experiment.load_vlm(config)
    acfg = networks.agent_config(config.agent)
    agent = networks.NavAgent(acfg)
    size = int(config.env.image_size)
    obs = networks.dummy_obs(acfg, 1, (size, size), clip.embed_dim, clip.embed_dim)
    mngr = checkpoint.manager(str(path), keep=10)
    for step in seeds:
        params = agent.init(jax.random.key(step), obs, agent.initial_carry(1))
        actors = {"env_state": {"agent_xy": jnp.zeros((config.ppo.num_envs, 2))}}
        checkpoint.save(mngr, step, {"learner": {"params": params}, "actors": actors}, config.to_json())
    (path / "config.json").write_text(config.to_json(indent=1))
    return clip


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    clip = save_run(path, get_config())
    members = np.random.default_rng(0).standard_normal((48, clip.embed_dim)).astype(np.float32)
    sb.save_support_bank(sb.build_support_bank(members, capacity=64, clip_id=clip.model_id, dtype=jnp.float32),
                         str(path / sb.SUPPORT_BANK_FILE))
    return str(path)


@pytest.fixture(scope="module")
def agent(run_dir):
    return policy_lib.load_policy(run_dir, 2)


@pytest.fixture(scope="module")
def objectnav(agent, data_dir):
    return ev.prepare(agent, "objectnav", episodes_path=str(data_dir / "objectnav" / "val.json.gz"),
                      goal_mode="sei", max_steps=MAX_STEPS)


# ------------------------------------------------------------------ reference: one episode at a time
def reference_episode(policy, params, prep, e, seed):
    """Habitat's episode loop for episode e alone (module docstring). Returns (metrics, actions)."""
    ep, data, settings = prep.episodes[e], prep.dataset, prep.settings
    episodes_e = data.source.episodes
    scene = prep.scenes[int(episodes_e.house[e])]
    agent, cam = settings.agent, settings.camera
    grid = geodesic.occupancy_grid(scene, inflate=agent.radius, agent_height=agent.height)
    field = geodesic.device_field(geodesic.distance_field(grid, episodes.goal_points(ep)), grid.cell, np.float32)
    field = field.astype(np.float16).astype(np.float32)  # as stored on device

    def dist(xy):
        iy, ix = np.clip(geodesic.world_to_cell_np(grid, xy), 0, np.array(field.shape) - 1)
        return float(field[iy, ix])

    packed = jax.tree.map(lambda x: x[int(episodes_e.house[e])], data.houses.packed)
    _, model = physics.make_template(physics.DEFAULT_SLOTS, agent)
    geoms = jax.tree.map(lambda a: jnp.asarray(a)[int(episodes_e.house[e])], data.houses.geoms)
    move = jax.jit(lambda pose, a: physics.move_agent(model, geoms, pose, a, agent))
    xy, yaw, pitch = np.asarray(episodes_e.start_xy[e]), float(episodes_e.start_yaw[e]), 0.0
    carry = policy.init_carry(1)
    d0 = dist(xy)
    path_length, actions = 0.0, []
    key = jax.random.fold_in(jax.random.key(seed), e)
    for t in range(settings.max_steps):
        rgb, depth = render.render(packed, np.array([*xy, agent.camera_height], np.float32), yaw, pitch,
                                   height=cam.height, width=cam.width, hfov_deg=cam.hfov_deg)
        obs = {"rgb": jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8)[None], "depth": depth[None, ..., None],
               "goal": data.source.goal[e][None]}
        action, carry, _ = policy.act(params, obs, carry, jax.random.fold_in(key, t)[None])
        action = int(action[0])
        actions.append(action)
        pose, _ = move(physics.AgentPose(xy=jnp.asarray(xy), yaw=jnp.float32(yaw), pitch=jnp.float32(pitch)),
                       jnp.int32(action))
        new_xy = np.asarray(pose.xy)
        path_length += float(np.linalg.norm(new_xy - xy))
        xy, yaw, pitch = new_xy, float(pose.yaw), float(pose.pitch)
        if action == STOP:
            break
    d = dist(xy)
    success = float(actions[-1] == STOP and d < ev.success_distance(prep.task))
    eff = d0 / max(path_length, d0) if max(path_length, d0) > 0 else 1.0
    progress = 1.0 - d / d0 if d0 > 0 else 1.0
    return {"success": success, "spl": success * eff, "soft_spl": max(0.0, progress) * eff,
            "distance_to_goal": d, "num_steps": float(len(actions))}, actions


def test_batch_evaluator_matches_one_episode_loop(agent, objectnav):
    """4 episodes in 3 slots (the fourth in the first slot to free up) == each episode alone, same seed: identical
    actions, the same metrics (habitat formulas evaluated here in NumPy)."""
    policy = agent.policy
    result = ev.evaluate(policy, agent.params, objectnav.dataset, objectnav.settings, seed=3, num_envs=NUM_ENVS,
                         progress=False)
    for e in range(objectnav.dataset.num_episodes):
        want, actions = reference_episode(policy, agent.params, objectnav, e, seed=3)
        n = len(actions)
        np.testing.assert_array_equal(result.trajectory["action"][:n, e], actions)
        assert np.all(result.trajectory["action"][n:, e] == STOP)  # frozen after the end
        assert np.all(result.trajectory["xy"][n:, e] == result.trajectory["xy"][n, e])
        for m, v in want.items():
            np.testing.assert_allclose(result.metrics[m][e], v, atol=2e-3, err_msg=f"episode {e} {m}")


def scripted(actions):
    """A Policy that plays `actions` (T,) then STOP, ignoring observations (step count in the carry)."""
    table = jnp.asarray(list(actions) + [STOP], jnp.int32)

    def act(params, obs, carry, keys, deterministic=False):
        return table[jnp.minimum(carry, len(table) - 1)], carry + 1, {}
    return ev.Policy(lambda b: jnp.zeros((b,), jnp.int32), act)


def test_episodes_do_not_depend_on_the_slots_they_ran_in(objectnav):
    """Slots take the next episode as theirs end: the random policy's episodes of unequal lengths, in
    1, 3 or 4 slots, take the same actions, poses and metrics; on_batch hands over each episode
    once, with the metrics it ended with."""
    seen = {}
    runs = {b: ev.evaluate(ev.RANDOM_POLICY, None, objectnav.dataset, objectnav.settings, seed=1, num_envs=b,
                           progress=False, on_batch=lambda i, m, b=b: seen.setdefault(b, []).append((i, m)))
            for b in (1, NUM_ENVS, 4)}
    assert len(set(runs[4].metrics["num_steps"])) > 1
    for b, r in runs.items():
        for k, v in r.trajectory.items():
            np.testing.assert_array_equal(v, runs[4].trajectory[k], err_msg=f"{b} slots: {k}")
        for m in ev.METRICS:
            np.testing.assert_array_equal(r.metrics[m], runs[4].metrics[m], err_msg=f"{b} slots: {m}")
        assert sorted(np.concatenate([i for i, _ in seen[b]]).tolist()) == [0, 1, 2, 3]
        for i, got in seen[b]:
            for m, v in got.items():
                np.testing.assert_array_equal(v, r.metrics[m][i])


def test_eval_benchmark_prints_its_figures(run_dir, tmp_path, capsys):
    """`python -m psljax.bench_eval` on a copy of the run (its own val episodes generated there):
    the best seconds of each slot count, and per call the success and episode length."""
    from psljax import bench_eval
    run = str(tmp_path / "run")
    shutil.copytree(run_dir, run, ignore=shutil.ignore_patterns("eval"))
    best = bench_eval.main([run, "--slots", "2", "--episodes", "3", "--houses", "1", "--rounds", "1"])
    assert list(best) == [2] and best[2] > 0
    out = capsys.readouterr().out
    assert "round 0 slots 2: " in out and "steps an episode" in out and f"slots 2: best {best[2]:.1f} s" in out


def test_metrics_of_hand_made_trajectories(objectnav):
    """A scripted path: path length = 0.25 m per unblocked forward step (turns add nothing);
    success only with STOP inside 0.1 m; soft SPL = max(0, 1 - d_T/d_0) * l*/max(l, l*);
    the forward-only policy never STOPs, so it runs max_steps actions and never succeeds."""
    plan = [MOVE_FORWARD, 2, MOVE_FORWARD, MOVE_FORWARD]
    r = ev.evaluate(scripted(plan), None, objectnav.dataset, objectnav.settings, num_envs=NUM_ENVS, progress=False)
    xy = r.trajectory["xy"]
    moved = np.linalg.norm(np.diff(xy[:len(plan) + 1], axis=0), axis=-1).sum(0)
    steps = np.linalg.norm(np.diff(xy[:len(plan) + 1], axis=0), axis=-1)
    assert np.all(np.isclose(steps, 0) | np.isclose(steps, 0.25, atol=1e-5))
    np.testing.assert_array_equal(r.metrics["num_steps"], len(plan) + 1)
    ev_episodes = objectnav.dataset.source.episodes
    d0 = np.asarray(jax.vmap(lambda i, p: episodes.eval_distance(ev_episodes, i, p))(
        jnp.arange(4), ev_episodes.start_xy))
    d = r.metrics["distance_to_goal"]
    eff = d0 / np.maximum(moved, d0)
    np.testing.assert_allclose(r.metrics["soft_spl"], np.maximum(0, 1 - d / d0) * eff, atol=1e-5)
    np.testing.assert_array_equal(r.metrics["success"], (d < 0.1).astype(np.float32))
    np.testing.assert_allclose(r.metrics["spl"], r.metrics["success"] * eff, atol=1e-6)

    f = ev.evaluate(ev.FORWARD_POLICY, None, objectnav.dataset, objectnav.settings, num_envs=NUM_ENVS,
                    progress=False)
    np.testing.assert_array_equal(f.metrics["num_steps"], MAX_STEPS)
    np.testing.assert_array_equal(f.metrics["success"], 0.0)


def test_summaries_in_percent_over_seeds_and_categories():
    per = {m: np.array([1.0, 0.0, 1.0, 0.0]) for m in ev.METRICS}
    per["distance_to_goal"] = np.array([0.05, 2.0, 0.0, 1.0])
    s = ev.summarize(per, ["chair", "bed", "chair", "chair"])
    assert s["overall"]["success"] == 50.0 and s["overall"]["distance_to_goal"] == pytest.approx(0.7625)
    assert s["per_category"]["chair"]["success"] == pytest.approx(200 / 3) and s["per_category"]["bed"]["episodes"] == 1
    both = ev.over_seeds([s, ev.summarize({m: np.ones(4) for m in ev.METRICS}, ["chair", "bed", "chair", "chair"])])
    assert both["overall"]["success"] == {"mean": 75.0, "std": 25.0}
    assert both["per_category"]["bed"]["success"] == {"mean": 50.0, "std": 50.0}
    assert "| psl | 75.0 ± 25.0 |" in ev.markdown_table("objectnav", "sei", {"psl": both})


# ------------------------------------------------------------------ end to end through the run
def test_shuffled_goals_come_from_other_episodes_of_the_same_house(objectnav):
    """The goal-blind control: every episode reads the goal of another episode in its house (a
    derangement: no episode keeps its own), and keeps its own start, goal points and success radius."""
    blind = ev.shuffle_goals(objectnav, seed=3)
    goal, src = np.asarray(blind.dataset.source.goal), objectnav.dataset.source
    rows = {tuple(g): i for i, g in enumerate(np.asarray(src.goal))}
    assert len(rows) == len(objectnav.episodes)  # the 4 episodes have distinct goal embeddings
    for i, g in enumerate(goal):
        j = rows[tuple(g)]
        assert j != i and objectnav.episodes[j]["scene_id"] == objectnav.episodes[i]["scene_id"]
    assert sorted(rows[tuple(g)] for g in goal) == list(range(len(goal)))
    for a, b in zip(jax.tree.leaves(blind.dataset.source.episodes), jax.tree.leaves(src.episodes)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(blind.dataset.source.success_radius, src.success_radius)


def load_script(name: str):
    """The module of scripts/<name>.py (the scripts folder is not a package)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, os.path.join(os.path.dirname(__file__), "..", "scripts",
                                                                     f"{name}.py"))
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_scan_and_go_follows_its_script(agent):
    """scripts/scan_and_go.py: 12 left turns while it scores each heading by cos(CLIP(frame), goal),
    then left turns to the best heading (NumPy argmax over the same frames), F forwards, STOP."""
    script = load_script("scan_and_go")
    from envs.physics import TURN_LEFT
    from psljax.clip import encode_image
    clip, forward, size = agent.clip, 3, int(agent.config.env.image_size)
    policy = script.scan_and_go(clip, forward)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (40, 2, size, size, 3), dtype=np.uint8)
    goal = rng.normal(size=(2, clip.embed_dim)).astype(np.float32)
    carry, actions = policy.init_carry(2), []
    for t in range(len(frames)):
        a, carry, _ = policy.act(clip.params["image"], {"rgb": jnp.asarray(frames[t]), "goal": jnp.asarray(goal)},
                                 carry, jax.random.split(jax.random.key(t), 2))
        actions.append(np.asarray(a))
    actions, ks = np.stack(actions, 1), []
    for b in range(2):
        z = np.asarray(encode_image(clip, clip.params["image"], jnp.asarray(frames[:12, b], jnp.float32) / 255.0))
        cos = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ (goal[b] / np.linalg.norm(goal[b]))
        k = int(np.argmax(cos))
        want = [TURN_LEFT] * (12 + k) + [MOVE_FORWARD] * forward + [STOP] * (40 - 12 - k - forward)
        assert actions[b].tolist() == want, (b, k)
        ks.append(k)
    assert ks[0] != ks[1] and max(ks) > 0  # the frames pick different headings: the argmax is exercised


def test_scan_and_climb_follows_its_script(agent):
    """scripts/scan_and_go.py --climb, against a cycle-by-cycle reference: scan 12 headings (left
    turns), NumPy argmax of cos(CLIP(frame), goal) over the scan's frames, turn back the shorter way,
    F forwards, and STOP right after the first scan whose best cosine is not above the last one's."""
    script = load_script("scan_and_go")
    from envs.physics import TURN_LEFT, TURN_RIGHT
    from psljax.clip import encode_image
    clip, forward, size, n, steps = agent.clip, 2, int(agent.config.env.image_size), 4, 90
    policy = script.scan_and_climb(clip, forward)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (steps, n, size, size, 3), dtype=np.uint8)
    goal = rng.normal(size=(n, clip.embed_dim)).astype(np.float32)
    carry, actions = policy.init_carry(n), []
    for t in range(steps):
        a, carry, _ = policy.act(clip.params["image"], {"rgb": jnp.asarray(frames[t]), "goal": jnp.asarray(goal)},
                                 carry, jax.random.split(jax.random.key(t), n))
        actions.append(np.asarray(a))
    actions, stopped = np.stack(actions, 1), []
    for b in range(n):
        z = np.asarray(encode_image(clip, clip.params["image"], jnp.asarray(frames[:, b], jnp.float32) / 255.0))
        cos = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ (goal[b] / np.linalg.norm(goal[b]))
        want, prev, scans = [], -np.inf, 0
        while len(want) + 12 < steps:
            scan = cos[len(want):len(want) + 12]
            want, scans = want + [TURN_LEFT] * 12, scans + 1
            if scan.max() <= prev:
                want.append(STOP)
                break
            k, prev = int(np.argmax(scan)), scan.max()
            want += ([TURN_LEFT] * k if k <= 6 else [TURN_RIGHT] * (12 - k)) + [MOVE_FORWARD] * forward
        m = min(len(want), steps)
        assert actions[b, :m].tolist() == want[:m], b
        stopped.append(scans if want[-1] == STOP else None)
    assert 2 in stopped and len(set(stopped)) > 1, stopped  # envs STOP after different numbers of scans


def test_goal_knowledge_records_the_evaluated_episodes(agent, data_dir):
    """scripts/goal_knowledge.py: its rollout takes evaluate's actions (same keys), so each episode's
    running steps equal evaluate's num_steps and its first pointgoal is the env's at the start; its
    centring subtracts each episode's mean (its AUC is psljax.results.auc, tested in test_results).
    Dead reckoning from the recorded previous action carries each step's true goal position into the
    next (always for turns and the tilt; for steps ahead, unless a wall stopped the agent), so true
    guesses gathered at any alpha stay true."""
    script = load_script("goal_knowledge")
    prep = ev.prepare(agent, "imagenav", episodes_path=str(data_dir / "imagenav" / "val.json.gz"), max_steps=MAX_STEPS)
    d = script.rollout(agent, prep)
    res = ev.evaluate(agent.policy, agent.params, prep.dataset, prep.settings, seed=0, progress=False)
    np.testing.assert_array_equal(d["valid"].sum(0), res.metrics["num_steps"])
    starts, _ = ev._start(ev.eval_env(prep.dataset, prep.settings), jnp.arange(4, dtype=jnp.int32), jax.random.key(0))
    np.testing.assert_allclose(d["pointgoal"][0], np.asarray(starts.obs["pointgoal"]), atol=1e-6)
    truth, body = script.goal_xy(d["pointgoal"]), prep.settings.agent
    moving = d["valid"][1:] & d["valid"][:-1] & ~d["first"][1:]
    carried = np.stack([script.dead_reckon(truth[t - 1], d["prev_action"][t], body) for t in range(1, len(truth))])
    exact = np.abs(carried - truth[1:]).max(-1) < 1e-4
    forward = d["prev_action"][1:] == MOVE_FORWARD
    assert moving.sum() >= 8 and exact[moving & ~forward].all() and exact[moving & forward].mean() > 0.5
    for alpha in (1.0, 0.3):
        gathered = script.integrated_guess(d["pointgoal"], d["prev_action"], d["first"], alpha, body)
        ok = np.ones(truth.shape[1], bool)   # episodes whose steps so far all went as dead reckoning says
        for t in range(1, len(truth)):
            ok &= exact[t - 1] | ~moving[t - 1]
            np.testing.assert_allclose(gathered[t][ok & d["valid"][t]], truth[t][ok & d["valid"][t]], atol=1e-4)
    rng = np.random.default_rng(0)
    z, g, episode = rng.normal(size=(12, 5)), rng.normal(size=(12, 5)), np.repeat([0, 1, 2], 4)
    cos = np.array([z[i] @ g[i] / np.linalg.norm(z[i]) / np.linalg.norm(g[i]) for i in range(12)])
    want = np.concatenate([cos[episode == e] - cos[episode == e].mean() for e in range(3)])
    np.testing.assert_allclose(script.centred_cos(z, g, episode), want, atol=1e-12)


def test_gvs_goals_picks_the_lowest_entropy_view(run_dir, data_dir, tmp_path):
    """scripts/gvs_goals.py: each ImageNav goal becomes the candidate view (the run's store grid
    around the house's base yaws) of lowest Eq. 1 entropy, found here by rendering every candidate
    alone and a NumPy softmax entropy; starts and goal points stay the episode's own."""
    script = load_script("gvs_goals")
    from psljax import goal_store as gs
    from psljax.clip import encode_image
    from psljax.text_queries import clip_text_encoder, object_text_query
    src, out = str(data_dir / "imagenav" / "val.json.gz"), str(tmp_path / "gvs" / "val.json.gz")
    script.main(["--episodes", src, "--out", out, run_dir])
    old, new = episodes.load_episodes(src), episodes.load_episodes(out)
    assert os.path.exists(tmp_path / "gvs" / "scenes")
    config = policy_lib.run_config(run_dir)
    clip = experiment.load_vlm(config)
    settings = experiment.store_settings(config, clip)
    q = np.asarray(object_text_query(clip_text_encoder(clip), settings.categories, settings.template))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    scene = episodes.dataset_scenes(src, old)[0]
    assert {ep["scene_id"] for ep in old} == {scene.seed}
    offsets, pitches = gs.view_grid(settings.num_yaws, settings.pitches_deg)
    base = gs.base_yaws(scene.seed, len(old))
    packed = gs.pack_house(scene)
    for i, (a, b) in enumerate(zip(old, new)):
        assert a["start_position"] == b["start_position"] and a["goals"][0]["position"] == b["goals"][0]["position"]
        entropy = []
        for off, pitch in zip(offsets, pitches):
            pos = jnp.asarray([[*a["goals"][0]["position"][:2], settings.camera_height]], jnp.float32)
            rgb, _ = render.render_batch(packed, jnp.zeros((1,), jnp.int32), pos, jnp.asarray([base[i] + off]),
                                         jnp.asarray([pitch]), height=settings.image_size, width=settings.image_size,
                                         hfov_deg=settings.hfov_deg)
            v = np.asarray(encode_image(clip, clip.params["image"], rgb))[0]
            logits = settings.temperature * (q @ (v / np.linalg.norm(v)))
            p = np.exp(logits - logits.max())
            p /= p.sum()
            entropy.append(-(p * np.log(p)).sum())
        k = int(np.argmin(entropy))
        g = b["goals"][0]
        assert np.isclose(np.cos(g["yaw"] - base[i] - offsets[k]), 1.0, atol=1e-5) and np.isclose(g["pitch"], pitches[k])
        assert g["hfov_deg"] == settings.hfov_deg and np.isclose(np.cos(episodes.quaternion_yaw(g["rotation"]) - g["yaw"]), 1)


@pytest.mark.parametrize("task,goal_mode", [("objectnav", "sei"), ("objectnav", "text"), ("objectnav", "nearest"),
                                            ("instancenav_text", "sei"), ("instancenav_image", None),
                                            ("imagenav", None)])
def test_every_task_and_goal_mode_end_to_end(run_dir, data_dir, task, goal_mode):
    kind = ev.TASKS[task][0]
    report = ev.evaluate_run(run_dir, task, episodes_path=str(data_dir / kind / "val.json.gz"), goal_mode=goal_mode,
                             max_steps=MAX_STEPS, baselines=task == "objectnav" and goal_mode == "sei",
                             num_envs=NUM_ENVS, progress=False)
    mode = goal_mode or "image"
    with gzip.open(data_dir / kind / "val.json.gz", "rt") as f:
        dataset = json.load(f)["episodes"]
    path = os.path.join(run_dir, "eval", f"{task}-{mode}.json")
    saved = json.load(open(path))
    assert saved["checkpoint"] == 2 and saved["goal_mode"] == mode and saved["num_episodes"] == 4
    assert saved["success_distance"] == (1.0 if task == "imagenav" else 0.1)
    assert saved["support_bank_members"] == (48 if mode in ("sei", "nearest") else None)  # the run's own bank
    methods = ["psl", "random", "forward"] if report["methods"].keys() != {"psl"} else ["psl"]
    assert list(saved["methods"]) == methods
    for m in methods:
        o = saved["methods"][m]["overall"]
        assert 0 <= o["success"]["mean"] <= 100 and 1 <= o["num_steps"]["mean"] <= MAX_STEPS
        rows = [r for r in saved["episodes"] if r["method"] == m]
        assert len(rows) == 4
        assert [r["start_distance"] for r in rows] == [float(e["info"]["geodesic_distance"]) for e in dataset]
        np.testing.assert_allclose(np.mean([r["spl"] for r in rows]) * 100, saved["methods"][m]["overall"]["spl"]["mean"],
                                   atol=1e-4)
    if "forward" in methods:
        assert saved["methods"]["forward"]["overall"]["num_steps"]["mean"] == MAX_STEPS
    if kind != "imagenav":
        assert set(saved["methods"]["psl"]["per_category"]) == {r["category"] for r in saved["episodes"]}
    lines = open(path.replace(".json", ".episodes.jsonl")).read().splitlines()
    assert len(lines) == 4 * len(methods)
    assert report["table"].splitlines()[2] == "| Method | SR | SPL | SoftSPL | DTG (m) |"


def test_train_split_generates_from_the_runs_own_houses(tmp_path):
    """--split train: a dataset of the run's training houses (config.env.houses), val: held-out
    val houses; each written once under RUN/eval/datasets/<kind>/."""
    config = get_config()
    for split, seeds in (("train", parse_houses(config.env.houses)[:3]), ("val", house_seeds("val", 3))):
        path = ev.default_episodes(str(tmp_path), "imagenav", config, split, num_episodes=12, num_houses=3)
        assert path == str(tmp_path / "eval" / "datasets" / "imagenav" / f"{split}.json.gz")
        eps = episodes.load_episodes(path)
        assert len(eps) == 12 and {int(e["scene_id"]) for e in eps} == set(seeds)  # every house gets episodes
    assert not set(parse_houses(config.env.houses)) & set(house_seeds("val", ev.DEFAULT_VAL_HOUSES))
    assert ev.DEFAULT_EPISODES >= 500 and ev.DEFAULT_VAL_HOUSES >= 20  # issue 12's evaluation defaults


def numpy_sei(query, bank, temperature):
    """Eq. 3 in NumPy: (unit query, softmax-weighted bank mean, unit) and the nearest member."""
    qn = query / np.linalg.norm(query, axis=-1, keepdims=True)
    bn = bank / np.linalg.norm(bank, axis=-1, keepdims=True)
    logits = temperature * qn @ bn.T
    w = np.exp(logits - logits.max(-1, keepdims=True))
    sei = (w / w.sum(-1, keepdims=True)) @ bank
    return qn, sei / np.linalg.norm(sei, axis=-1, keepdims=True), bn[np.argmax(logits, -1)]


def test_goal_modes_give_their_embeddings(agent, data_dir, objectnav):
    """text: the unit CLIP text query; sei: Eq. 3 over the bank (a NumPy softmax here); nearest:
    the bank member of highest cosine."""
    eps = objectnav.episodes
    query = goals.text_queries(agent, "objectnav", eps)
    bank = sb.load_support_bank(os.path.join(agent.run_dir, sb.SUPPORT_BANK_FILE)).members.astype(np.float64)
    temperature = experiment.store_settings(agent.config, agent.clip).temperature
    want = dict(zip(("text", "sei", "nearest"), numpy_sei(query, bank, temperature)))
    for mode, z in want.items():
        got = goals.goal_embeddings(agent, "objectnav", mode, eps, objectnav.scenes, objectnav.dataset.source.episodes)
        np.testing.assert_allclose(got, z, atol=2e-4, err_msg=mode)


def test_bank_variants_and_sei_over_a_bank_file(agent, run_dir, data_dir, objectnav, tmp_path):
    """`goals bank --instances` (Table 5's IIN support set) holds the dataset's goal-image
    embeddings (lambda 1: every distinct one); --size draws that many of them; SEI with
    `bank_path` retrieves from that file (NumPy Eq. 3)."""
    inst = str(data_dir / "instancenav" / "val.json.gz")
    eps = episodes.load_episodes(inst)
    scenes = episodes.dataset_scenes(inst, eps)
    images = goals.goal_embeddings(agent, "instancenav_image", "image", eps, scenes,
                                   episodes.build_eval_episodes(eps, scenes))
    path = str(tmp_path / "iin.npz")
    goals.main(["bank", "--run", run_dir, "--instances", inst, "--out", path])
    members = sb.load_support_bank(path, clip_id=agent.clip.model_id).members.astype(np.float32)
    cos = members @ images.T
    assert np.all(cos.max(0) > 0.999) and np.all(cos.max(1) > 0.999)  # every image is a member, and no other
    two = goals.bank_variant(agent, instances=inst, size=2, seed=3).members.astype(np.float32)
    np.testing.assert_allclose(two, images[np.random.default_rng(3).permutation(len(images))[:2]], atol=2e-3)
    query = goals.text_queries(agent, "objectnav", objectnav.episodes)
    temperature = experiment.store_settings(agent.config, agent.clip).temperature
    got = goals.goal_embeddings(agent, "objectnav", "sei", objectnav.episodes, objectnav.scenes,
                                objectnav.dataset.source.episodes, bank_path=path)
    np.testing.assert_allclose(got, numpy_sei(query, members.astype(np.float64), temperature)[1], atol=2e-4)


def test_bank_from_another_store(agent, run_dir, tmp_path):
    """`goals bank --store FILE` draws from that store's views (Supp. Fig. VI banks larger than the
    run's own store); a store of another CLIP model, or --store beside --instances, is refused."""
    import dataclasses

    from psljax import goal_store as gs
    store = experiment.world(agent.config, ".cache", agent.clip)[-1]
    path = str(tmp_path / "store.npz")
    gs.save_goal_store(store, path)
    views = np.asarray(store.embeddings, np.float32).reshape(-1, store.embeddings.shape[-1])
    out = str(tmp_path / "bank.npz")
    goals.main(["bank", "--run", run_dir, "--store", path, "--size", "3", "--seed", "1", "--out", out])
    members = sb.load_support_bank(out, clip_id=agent.clip.model_id).members.astype(np.float32)
    np.testing.assert_allclose(members, views[np.random.default_rng(1).permutation(len(views))[:3]], atol=2e-3)
    other = str(tmp_path / "other.npz")
    gs.save_goal_store(dataclasses.replace(store, settings=dataclasses.replace(store.settings, clip_id="other")), other)
    with pytest.raises(ValueError, match="other"):
        goals.bank_variant(agent, store=other, size=3)
    with pytest.raises(ValueError, match="not both"):
        goals.bank_variant(agent, store=path, instances=path)


def test_videos_and_sweep_files_are_valid(run_dir, data_dir):
    episodes_path = str(data_dir / "objectnav" / "val.json.gz")
    report = ev.evaluate_run(run_dir, "objectnav", episodes_path=episodes_path, max_steps=MAX_STEPS, videos=2,
                             baselines=False, num_envs=NUM_ENVS, progress=False)
    assert len(report["videos"]) == 2
    for path, row in zip(report["videos"], report["episodes"][:2]):
        reader = imageio.get_reader(path)
        frames = [f for f in reader]
        assert len(frames) == row["num_steps"] + 1 and frames[0].shape == (256, 768, 3)

    out = eval_cli.main(["--run", run_dir, "--task", "objectnav", "--episodes", episodes_path, "--all-checkpoints",
                         "--max-steps", str(MAX_STEPS), "--num-envs", str(NUM_ENVS), "--no-progress"])
    rows = open(out["csv"]).read().splitlines()
    assert rows[0] == "step,env_steps,success,spl,soft_spl,distance_to_goal,best" and len(rows) == 3
    assert sum(int(r.split(",")[-1]) for r in rows[1:]) == 1
    png = imageio.imread(out["png"])
    assert png.ndim == 3 and png.shape[0] > 100
    best = json.load(open(out["best_file"]))
    assert ev.resolve_checkpoint(run_dir, "best", "objectnav", "sei") == best["step"] == out["best"]["step"]


def test_sweep_goes_past_a_damaged_checkpoint(tmp_path, run_dir, data_dir):
    """Checkpoint 1's state damaged: the sweep reports it, still evaluates checkpoint 2 and writes
    the CSV, the plot and the best file."""
    other = tmp_path / "run"
    shutil.copytree(run_dir, other, ignore=shutil.ignore_patterns("eval"))
    damage_checkpoint(other, 1, "state")
    out = sweep.sweep(str(other), "objectnav", episodes_path=str(data_dir / "objectnav" / "val.json.gz"),
                      max_steps=MAX_STEPS, num_envs=NUM_ENVS, progress=False)
    assert list(out["damaged"]) == [1] and "checkpoint 1 (" in out["damaged"][1]
    rows = open(out["csv"]).read().splitlines()
    assert len(rows) == 2 and rows[1].startswith("2,") and rows[1].endswith(",1")
    best = json.load(open(out["best_file"]))
    assert best["step"] == 2 and best["damaged_steps"] == [1] and os.path.exists(out["png"])
    assert "| 1 | damaged: not evaluated |" in out["table"]


def test_policy_loads_with_damaged_env_state(tmp_path, run_dir, agent):
    """load_policy reads the learner params only: a checkpoint whose env-state arrays can no longer
    be read (their tree metadata broken; a whole-state restore fails) still gives the same policy."""
    import orbax.checkpoint as ocp
    damaged = tmp_path / "damaged"
    shutil.copytree(run_dir, damaged, ignore=shutil.ignore_patterns("eval"))
    path = damaged / "checkpoints" / "2" / "state" / "_METADATA"
    meta = json.load(open(path))
    broken = [k for k in meta["tree_metadata"] if "actors" in k]
    assert broken
    for k in broken:
        meta["tree_metadata"][k]["value_metadata"]["value_type"] = "damaged"
    json.dump(meta, open(path, "w"))
    with pytest.raises(ValueError, match="damaged"):
        checkpoint.manager(str(damaged), keep=10).restore(2, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    loaded = policy_lib.load_policy(str(damaged), "latest", clip=agent.clip)
    assert loaded.step == 2 and loaded.policy is agent.policy
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(agent.params)):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------ bad input, before compilation
def test_bad_runs_fail_clearly(tmp_path, run_dir):
    (tmp_path / "config.json").write_text(get_config().to_json())
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ev.resolve_checkpoint(str(tmp_path), "latest")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        policy_lib.run_config(str(tmp_path / "nothing"))
    with pytest.raises(ValueError, match=r"not among the run's checkpoints \[1, 2\]"):
        ev.resolve_checkpoint(run_dir, "7")
    with pytest.raises(FileNotFoundError, match="run the sweep first"):
        ev.resolve_checkpoint(run_dir, "best", "instancenav_text", "nearest")

    other = tmp_path / "other"
    shutil.copytree(run_dir, other, ignore=shutil.ignore_patterns("eval"))
    config = get_config()
    config.agent.core_hidden = 32
    (other / "config.json").write_text(config.to_json())
    with pytest.raises(ValueError, match=r"another architecture.*agent.core_hidden: 64 \(checkpoint\) vs 32"):
        policy_lib.load_policy(str(other), 2)

    small = tmp_path / "small"
    save_run(small, config, seeds=(1,))  # params of a 32-unit core ...
    (small / "config.json").write_text(get_config().to_json())
    meta = small / "checkpoints" / "1" / "meta" / "metadata"  # ... under the meta config of a 64-unit one
    saved = json.load(open(meta))
    saved["config"]["agent"]["core_hidden"] = 64
    json.dump(saved, open(meta, "w"))
    with pytest.raises(ValueError, match=r"checkpoint 1: params/params/actor/kernel has shape \(32, 6\), this architecture needs \(64, 6\)"):
        policy_lib.load_policy(str(small), 1)


def test_bad_tasks_and_datasets_fail_clearly(tmp_path, agent, data_dir):
    with pytest.raises(ValueError, match="task = 'pointnav'"):
        ev.check_task("pointnav")
    with pytest.raises(ValueError, match="goal mode = 'clip'"):
        ev.check_task("objectnav", "clip")
    # a text goal's default mode is the method's: ZSON's raw text embedding, PSL's SEI
    assert [ev.check_task("objectnav", None, k) for k in ("zson", "psl", None)] == ["text", "sei", "sei"]
    assert ev.check_task("instancenav_text", "sei", "zson") == "sei" and ev.check_task("imagenav", None, "zson") == "image"
    zson_run = tmp_path / "zson-run"
    zson_run.mkdir()
    (zson_run / "config.json").write_text('{"agent": {"kind": "zson"}}')
    assert ev.run_agent_kind(str(zson_run)) == "zson" and ev.run_agent_kind(str(tmp_path / "none")) is None
    with pytest.raises(ValueError, match="holds objectnav episodes; task imagenav needs a imagenav dataset"):
        ev.prepare(agent, "imagenav", episodes_path=str(data_dir / "objectnav" / "val.json.gz"))
    import dataclasses
    mute = agent._replace(clip=dataclasses.replace(agent.clip, text_module=None))
    with pytest.raises(ValueError, match="needs a text goal, but the run's VLM .* has no text tower"):
        ev.prepare(mute, "objectnav", episodes_path=str(data_dir / "objectnav" / "val.json.gz"))

    with gzip.open(data_dir / "objectnav" / "val.json.gz", "rt") as f:
        data = json.load(f)
    del data["episodes"][2]["start_rotation"]
    bad = tmp_path / "bad" / "val.json.gz"
    episodes.write_dataset(str(bad), data)
    with pytest.raises(ValueError, match=r"val.json.gz: episode 2: missing field 'start_rotation'"):
        ev.prepare(agent, "objectnav", episodes_path=str(bad))

    lost = tmp_path / "lost" / "val.json.gz"  # no scenes/ beside it, and houses of another room count
    os.makedirs(lost.parent)
    shutil.copy(data_dir / "objectnav" / "val.json.gz", lost)
    with pytest.raises(ValueError, match=r"lost/val.json.gz: episode 0: .* scenes \[1000000\] are missing"):
        ev.prepare(agent, "objectnav", episodes_path=str(lost))


def test_export_ships_the_policy_alone(tmp_path, run_dir, agent):
    """psljax.export: a folder eval.py takes, whose policy and support bank equal the run's, with
    neither the env state nor the optimiser in its checkpoint; an existing folder is refused."""
    from psljax import export
    out = export.export_policy(run_dir, str(tmp_path / "ship"), step=2)
    shipped = policy_lib.load_policy(out)
    assert shipped.step == 2 and shipped.agent_cfg == agent.agent_cfg
    for a, b in zip(jax.tree.leaves(shipped.params[0]), jax.tree.leaves(agent.params[0])):
        np.testing.assert_array_equal(a, b)
    import orbax.checkpoint as ocp
    meta = checkpoint.manager(out, keep=1).restore(2, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    assert meta["shapes"] and all(k.startswith("['learner']['params']") for k in meta["shapes"])
    bank, want = (np.load(os.path.join(d, sb.SUPPORT_BANK_FILE)) for d in (out, run_dir))
    assert set(bank.files) == set(want.files)
    for k in want.files:
        np.testing.assert_array_equal(bank[k], want[k])
    with pytest.raises(ValueError, match="exists and is not empty"):
        export.export_policy(run_dir, out)
