"""Episode spaces (device ImageNav sampling) and evaluation datasets on two tiny hand-made houses.

References: scipy-free geodesics come from test_geodesic's heapq Dijkstra; visibility is checked
with `mujoco.mj_ray` through the same pixel rays, cast on the scene's MJCF."""
import dataclasses
import gzip
import json
import math

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import episodes, geodesic, goal_pools
from envs.config import AgentConfig, TaskConfig
from envs.mjcf import scene_to_mjcf
from envs.scene import COLORS, STRUCTURE, Primitive, Scene, SceneObject
from test_geodesic import _dijkstra_ref, two_room_scene


def _object(oid, category, color, material, size, xy, half, height, room_id, yaw=0.0):
    prim = Primitive("box", (xy[0], xy[1], height / 2), yaw, (half[0], half[1], height / 2), COLORS[color],
                     material, oid)
    r = abs(math.cos(yaw)) * half[0] + abs(math.sin(yaw)) * half[1], abs(math.sin(yaw)) * half[0] + abs(math.cos(yaw)) * half[1]
    bbox = ((xy[0] - r[0], xy[1] - r[1], 0.0), (xy[0] + r[0], xy[1] + r[1], height))
    return SceneObject(oid, category, color, material, size, (xy[0], xy[1], 0.0), yaw, bbox, room_id, (prim,))


def furnished_scene() -> Scene:
    """The two-room house plus: two identical red chairs near the plant in the bedroom (neither
    description singles it out), a red chair in the living room (its room does), and a tall
    cabinet that hides the sofa from the room's far corner."""
    base = two_room_scene()
    extra = (
        _object(2, "chair", "red", "plastic", "small", (3.45, 2.05), (0.2, 0.2), 0.9, 1),
        _object(3, "chair", "red", "plastic", "small", (5.55, 2.05), (0.2, 0.2), 0.9, 1),
        _object(4, "chair", "red", "plastic", "small", (2.6, 0.4), (0.2, 0.2), 0.9, 0),
        _object(5, "cabinet", "brown", "wood", "large", (0.7, 1.8), (0.5, 0.08), 2.0, 0, yaw=0.4),
    )
    return dataclasses.replace(base, objects=base.objects + extra)


def one_room_scene() -> Scene:
    """A smaller second house (one 3 x 2.5 m room with the sofa) for padding."""
    base = two_room_scene()
    walls = tuple(
        Primitive("box", pos, 0.0, size, COLORS["gray"], "wood", STRUCTURE)
        for pos, size in (((1.5, -0.05, 1.3), (1.5, 0.05, 1.3)), ((1.5, 2.55, 1.3), (1.5, 0.05, 1.3)),
                          ((-0.05, 1.25, 1.3), (0.05, 1.25, 1.3)), ((3.05, 1.25, 1.3), (0.05, 1.25, 1.3))))
    return dataclasses.replace(base, seed=8, rooms=base.rooms[:1], structure=walls, objects=base.objects[:1])


# ----------------------------------------------------------------------------------------------
# mj_ray visibility reference.


def _pixel_dirs(yaw, pitch, view):
    """World ray directions (H*W, 3) of DESIGN.md's camera model (up = world up at pitch 0)."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    up = np.cross(r, f)
    h, w, t = view["height"], view["width"], math.tan(math.radians(view["hfov_deg"]) / 2)
    u = (2 * (np.arange(w) + 0.5) / w - 1) * t
    v = (1 - 2 * (np.arange(h) + 0.5) / h) * t * h / w
    return (f + u[None, :, None] * r + v[:, None, None] * up).reshape(-1, 3)


class RayReference:
    """mj_ray over the scene's visual geoms (group 0, `prim_i`) only."""

    def __init__(self, scene):
        self.model = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene))
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        prims = scene.primitives
        self.owner = {}
        for g in range(self.model.ngeom):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g)
            if name and name.startswith("prim_"):
                self.owner[g] = prims[int(name[5:])].object_id
        self.groups = np.array([1, 0, 0, 0, 0, 0], np.uint8)

    def fraction(self, eye, obj, view=episodes.VISIBILITY_VIEW):
        """Fraction of the visibility view's rays (aimed at obj's bbox centre) whose first hit is obj."""
        centre = np.mean(np.array(obj.bbox), axis=0)
        d = centre - np.asarray(eye, np.float64)
        yaw, pitch = math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1]))
        hits, gid = 0, np.zeros(1, np.int32)
        dirs = _pixel_dirs(yaw, pitch, view)
        for v in dirs:
            dist = mujoco.mj_ray(self.model, self.data, np.asarray(eye, np.float64), v, self.groups, 1, -1, gid)
            # The renderer ignores hits beyond max_depth (10 m of z-depth); none are that far here.
            hits += dist >= 0 and self.owner.get(int(gid[0])) == obj.object_id
        return hits / len(dirs)


# ----------------------------------------------------------------------------------------------
# Device episode space.


@pytest.fixture(scope="module")
def houses():
    return [two_room_scene(), one_room_scene()]


@pytest.fixture(scope="module")
def space(houses):
    return goal_pools.build_episode_space(houses, num_goals=4, seed=3)


@pytest.fixture(scope="module")
def grids(houses):
    return [geodesic.occupancy_grid(h) for h in houses]


def test_goal_pool_spreads_goals_over_the_main_floor(houses, grids):
    grid = grids[0]
    pool = goal_pools.goal_pool(houses[0], grid, 5, np.random.default_rng(0))
    floor = goal_pools.main_component(grid)
    assert floor[pool.goal_cells[:, 0], pool.goal_cells[:, 1]].all()
    assert len({tuple(c) for c in pool.goal_cells}) == 5
    ref = _dijkstra_ref(np.asarray(grid.free), grid.cell, [tuple(pool.goal_cells[2])])
    np.testing.assert_allclose(pool.fields[2], ref, rtol=1e-5)
    # Farthest-point sampling: goal k is the candidate (more than 0.3 m of floor around it)
    # farthest from goals 0..k-1.
    cells = np.argwhere(floor)
    walls = np.argwhere(~floor)
    clear = np.array([np.hypot(*(walls - c).T).min() * grid.cell > 0.3 for c in cells])
    nearest = np.min(pool.fields[:3], axis=0)
    assert nearest[tuple(pool.goal_cells[3])] == nearest[cells[clear, 0], cells[clear, 1]].max()
    assert min(pool.fields[i][tuple(pool.goal_cells[j])] for i in range(5) for j in range(5) if i != j) > 1.0


def test_episode_space_pads_houses_to_common_shapes(space, grids):
    chex.assert_shape(space.free, (2, 50, 120))
    chex.assert_shape(space.goal_field, (2, 4, 50, 120))
    chex.assert_type(space.goal_field, jnp.float16)
    assert space.cell == 0.05
    np.testing.assert_array_equal(np.asarray(space.free[1, :, :60]), np.asarray(grids[1].free))
    assert not np.asarray(space.free[1, :, 60:]).any()
    assert (np.asarray(space.goal_field[1, :, :, 60:]) == geodesic.UNREACHABLE).all()
    assert np.asarray(space.num_nav).tolist() == [int(goal_pools.main_component(g).sum()) for g in grids]
    np.testing.assert_array_equal(np.asarray(space.seed), [7, 8])


def test_episode_space_is_the_same_built_by_two_processes(houses, space):
    # The houses shared by two spawned processes (as experiment.world shares its hundreds) give,
    # array for array, the space this process built alone.
    two = goal_pools.build_episode_space(houses, num_goals=4, seed=3, processes=2)
    for name in ("free", "origin", "goal_xy", "goal_field", "nav_cells", "num_nav", "seed"):
        np.testing.assert_array_equal(np.asarray(getattr(two, name)), np.asarray(getattr(space, name)), err_msg=name)
    assert two.cell == space.cell


@pytest.fixture(scope="module")
def sampled(space):
    keys = jax.random.split(jax.random.key(0), 256)
    house = jnp.arange(256) % 2
    fn = jax.jit(jax.vmap(goal_pools.sample_imagenav_episode, (0, None, 0, None, None)))
    return house, fn(keys, space, house, 1.5, 3.0), fn


def test_device_episodes_respect_range_and_are_collision_free(houses, grids, space, sampled):
    house, ep, _ = sampled
    start, yaw, goal, geo = (np.asarray(x) for x in ep)
    chex.assert_shape(start, (256, 2))
    chex.assert_type(goal, np.int32)
    assert ((geo >= 1.5) & (geo <= 3.0)).all()
    assert ((yaw >= -math.pi) & (yaw < math.pi)).all() and yaw.std() > 1.0
    radius = AgentConfig().radius
    for h in (0, 1):
        sel = house == h
        boxes, _ = geodesic.footprint_boxes(houses[h])
        clearance = geodesic.rect_distance(start[sel].astype(np.float64), boxes).min(-1)
        assert (clearance >= radius - 1e-5).all()
        cells = geodesic.world_to_cell_np(grids[h], start[sel])
        assert np.asarray(grids[h].free)[cells[:, 0], cells[:, 1]].all()
        goals_xy = np.asarray(space.goal_xy[h])[goal[sel]]
        for s, g, d in list(zip(start[sel], goals_xy, geo[sel]))[:20]:
            assert geodesic.geodesic_distance(grids[h], s, g) == pytest.approx(d, abs=5e-3)
    got = jax.vmap(goal_pools.distance_to_goal, (None, 0, 0, 0))(space, house, jnp.asarray(goal), jnp.asarray(start))
    np.testing.assert_allclose(np.asarray(got), geo, atol=1e-6)


def test_device_sampling_covers_houses_and_goals(sampled):
    house, ep, _ = sampled
    goal = np.asarray(ep.goal_idx)
    for h in (0, 1):
        assert len(set(goal[np.asarray(house) == h].tolist())) >= 3
        assert len({tuple(p) for p in np.asarray(ep.start_xy)[np.asarray(house) == h].round(3)}) > 100


def test_stack_pools_rejects_bad_ranges(houses, grids):
    pool = goal_pools.goal_pool(houses[1], grids[1], 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="house 8: only"):
        goal_pools.stack_pools([pool], TaskConfig(min_geodesic=9.0, max_geodesic=10.0))


# ----------------------------------------------------------------------------------------------
# Datasets.


@pytest.fixture(scope="module")
def furnished():
    return furnished_scene()


@pytest.fixture(scope="module")
def rays(furnished):
    return RayReference(furnished)


@pytest.fixture(scope="module")
def datasets(furnished, tmp_path_factory):
    out = {}
    for task in episodes.TASKS:
        data = episodes.generate_dataset(task, [furnished], 6, seed=1)
        path = str(tmp_path_factory.mktemp(task) / "val.json.gz")
        episodes.write_dataset(path, data)
        out[task] = (data, path)
    return out


def test_round_trip_through_json_gz(datasets):
    for task, (data, path) in datasets.items():
        loaded = episodes.load_episodes(path)
        assert len(loaded) == 6, task
        table = episodes.SHARED_GOALS.get(task)
        for a, b in zip(data["episodes"], loaded):
            want = dict(a)
            if table:
                want["goals"] = data[table[0]][f"{a['scene_id']}_{a[table[1]]}"]
            assert b == want


def test_starts_are_navigable_and_geodesics_match(furnished, datasets):
    grid = geodesic.occupancy_grid(furnished)
    floor = goal_pools.main_component(grid)
    for task, (_, path) in datasets.items():
        for ep in episodes.load_episodes(path):
            xy = ep["start_position"][:2]
            iy, ix = geodesic.world_to_cell_np(grid, xy)
            assert floor[iy, ix] and ep["start_position"][2] == 0.0
            assert math.isclose(np.linalg.norm(ep["start_rotation"]), 1.0, rel_tol=1e-6)
            goals = np.array([vp[:2] for g in ep["goals"] for vp in g.get("view_points", [g["position"]])])
            ref = _dijkstra_ref(np.asarray(grid.free), grid.cell, [tuple(c) for c in geodesic.world_to_cell_np(grid, goals)])
            assert ref[iy, ix] == pytest.approx(ep["info"]["geodesic_distance"], abs=1e-3), (task, ep["episode_id"])
            assert 1.0 <= ep["info"]["geodesic_distance"] <= 10.0


def test_objectnav_viewpoints_are_near_navigable_and_see_the_object(furnished, datasets, rays):
    grid = geodesic.occupancy_grid(furnished)
    floor = goal_pools.main_component(grid)
    data, _ = datasets["objectnav"]
    assert {k.split("_", 1)[1] for k in data["goals_by_category"]} == {"sofa", "chair", "plant"}
    assert len(data["goals_by_category"]["7_chair"]) == 3
    rng = np.random.default_rng(0)
    for key, goals in data["goals_by_category"].items():
        for g in goals:
            obj = furnished.objects[g["object_id"]]
            vps = np.array(g["view_points"])
            assert len(vps) and (vps[:, 2] == 0).all()
            box = geodesic.object_footprint(obj)[None]
            assert (geodesic.rect_distance(vps[:, :2], box) <= episodes.VIEWPOINT_RADIUS + 1e-6).all()
            cells = geodesic.world_to_cell_np(grid, vps[:, :2])
            assert floor[cells[:, 0], cells[:, 1]].all()
            for vp in vps[rng.choice(len(vps), min(3, len(vps)), replace=False)]:
                assert rays.fraction((vp[0], vp[1], 0.88), obj) > 0, (key, vp)


def test_hidden_points_are_not_viewpoints(furnished, datasets, rays):
    """Behind the cabinet, in the room's corner, the sofa is within 1 m but out of sight."""
    sofa = next(g for g in datasets["objectnav"][0]["goals_by_category"]["7_sofa"])
    vps = {tuple(np.round(v[:2], 3)) for v in sofa["view_points"]}
    hidden = (0.425, 2.125)
    assert geodesic.rect_distance(np.array(hidden), geodesic.object_footprint(furnished.objects[0])[None])[0] <= 1.0
    assert rays.fraction((*hidden, 0.88), furnished.objects[0]) == 0
    assert hidden not in vps
    assert (0.425, 0.625) in vps


def test_instancenav_describes_only_distinguishable_instances(furnished, datasets, rays):
    data, path = datasets["instancenav"]
    eps = episodes.load_episodes(path)
    chosen = {ep["goal_object_id"] for ep in eps}
    assert chosen == {0, 1, 4}  # sofa, plant, the living-room chair; chairs 2 and 3 look alike
    for ep in eps:
        obj = furnished.objects[ep["goal_object_id"]]
        attrs = ep["attribute_data"]
        assert attrs["intrinsic_attributes"] == f"a {obj.size} {obj.color} {obj.material} {obj.category}"
        cam = ep["goal_camera"]
        assert cam["hfov_deg"] in (60, 70, 80, 90, 100) and 0.4 <= cam["position"][2] <= 1.6
        centre = np.mean(np.array(obj.bbox), axis=0)
        d = centre - np.array(cam["position"])
        assert 1.0 - 1e-3 <= math.hypot(d[0], d[1]) <= 2.5 + 1e-3
        assert cam["yaw"] == pytest.approx(math.atan2(d[1], d[0]), abs=1e-3)
        assert cam["pitch"] == pytest.approx(math.atan2(d[2], math.hypot(d[0], d[1])), abs=1e-3)
        assert rays.fraction(cam["position"], obj) >= episodes.MIN_GOAL_IMAGE_FRACTION
    for ep in eps:  # no other same-category instance gets the same text
        text = episodes.describe(furnished, furnished.objects[ep["goal_object_id"]])
        for other in furnished.objects:
            if other.category == ep["object_category"] and other.object_id != ep["goal_object_id"]:
                twin_text = episodes.describe(furnished, other)
                assert (twin_text["intrinsic_attributes"], twin_text["extrinsic_attributes"]) != (
                    text["intrinsic_attributes"], text["extrinsic_attributes"])
    chair = next(ep for ep in eps if ep["goal_object_id"] == 4)["attribute_data"]
    assert chair["extrinsic_attributes"].endswith("in the living room")
    plant = next(ep for ep in eps if ep["goal_object_id"] == 1)["attribute_data"]
    assert plant["extrinsic_attributes"] == "next to two red chairs in the bedroom"
    twin = episodes.describe(furnished, furnished.objects[2])
    assert twin["extrinsic_attributes"] == "next to a green plant in the bedroom"
    assert episodes.fits(furnished, twin["facts"], furnished.objects[3])


# ----------------------------------------------------------------------------------------------
# Bad files.


def _write_raw(path, data):
    with gzip.open(path, "wt") as f:
        json.dump(data, f)


def test_bad_files_name_the_episode(datasets, tmp_path):
    data, _ = datasets["objectnav"]
    cases = []
    missing = json.loads(json.dumps(data))
    del missing["episodes"][2]["start_rotation"]
    cases.append((missing, "episode 2: missing field 'start_rotation'"))
    unreachable = json.loads(json.dumps(data))
    unreachable["episodes"][3]["info"]["geodesic_distance"] = float("inf")
    cases.append((unreachable, "episode 3: info.geodesic_distance = inf"))
    no_vp = json.loads(json.dumps(data))
    key = f"7_{no_vp['episodes'][1]['object_category']}"
    no_vp["goals_by_category"][key][0]["view_points"] = []
    cases.append((no_vp, "episode 1: goals\\[0\\] has no view_points"))
    dup = json.loads(json.dumps(data))
    dup["episodes"][4]["episode_id"] = "0"
    cases.append((dup, "episode 0: duplicate episode_id"))
    bad_pos = json.loads(json.dumps(data))
    bad_pos["episodes"][5]["start_position"] = [1.0, 2.0]
    cases.append((bad_pos, "episode 5: 'start_position' must be a list of 3"))
    for i, (d, msg) in enumerate(cases):
        path = str(tmp_path / f"bad{i}.json.gz")
        _write_raw(path, d)
        with pytest.raises(ValueError, match=f"bad{i}.json.gz: {msg}"):
            episodes.load_episodes(path)
    (tmp_path / "plain.json.gz").write_text("{}")
    with pytest.raises(ValueError, match="plain.json.gz: not a gzip"):
        episodes.load_episodes(str(tmp_path / "plain.json.gz"))


def test_cli_writes_dataset_and_scenes(tmp_path, capsys):
    from envs.scene import generate_house, house_seeds

    out = tmp_path / "imagenav" / "val" / "val.json.gz"
    episodes.main(["--task", "imagenav", "--split", "val", "--num-episodes", "5", "--num-houses", "1",
                   "--out", str(out)])
    eps = episodes.load_episodes(str(out))
    seed = house_seeds("val", 1)[0]
    assert len(eps) == 5 and {ep["scene_id"] for ep in eps} == {seed}
    assert Scene.from_json((out.parent / "scenes" / f"{seed}.json").read_text()) == generate_house(seed)
    assert episodes.dataset_scenes(str(out), eps) == [generate_house(seed)]
    assert "wrote 5 imagenav episodes from 1 houses" in capsys.readouterr().out


def test_eval_episodes_gather_distances_on_device(furnished, datasets):
    for task, (_, path) in datasets.items():
        eps = episodes.load_episodes(path)
        ev = episodes.build_eval_episodes(eps, [one_room_scene(), furnished])
        assert np.asarray(ev.house).tolist() == [1] * len(eps)
        fn = jax.jit(jax.vmap(episodes.eval_distance, (None, 0, 0)))
        idx = jnp.arange(len(eps))
        at_start = np.asarray(fn(ev, idx, ev.start_xy))
        np.testing.assert_allclose(at_start, [ep["info"]["geodesic_distance"] for ep in eps], atol=5e-3)
        first_goal = jnp.asarray(np.array([episodes.goal_points(ep)[0] for ep in eps], np.float32))
        assert (np.asarray(fn(ev, idx, first_goal)) == 0).all()
        yaw = [episodes.quaternion_yaw(ep["start_rotation"]) for ep in eps]
        np.testing.assert_allclose(np.asarray(ev.start_yaw), yaw, atol=1e-6)
        if task == "objectnav":  # one field per category of the house
            chex.assert_axis_dimension(ev.goal_field, 0, len({ep["object_category"] for ep in eps}))
        if task == "instancenav":
            np.testing.assert_allclose(np.asarray(ev.camera_hfov_deg), [ep["goal_camera"]["hfov_deg"] for ep in eps])


def test_eval_episodes_reject_mismatched_houses(furnished, datasets):
    eps = episodes.load_episodes(datasets["objectnav"][1])
    with pytest.raises(ValueError, match="episode 0: scene 7 is not among"):
        episodes.build_eval_episodes(eps, [one_room_scene()])
    with pytest.raises(ValueError, match="repeat"):
        episodes.build_eval_episodes(eps, [furnished, two_room_scene()])
    eps[2] = {**eps[2], "info": {"geodesic_distance": eps[2]["info"]["geodesic_distance"] + 1.0}}
    with pytest.raises(ValueError, match="episode 2: geodesic from the start"):
        episodes.build_eval_episodes(eps, [furnished])


def test_dataset_scenes_prefer_the_stored_json(furnished, datasets, tmp_path):
    data, _ = datasets["objectnav"]
    path = tmp_path / "val.json.gz"
    episodes.write_dataset(str(path), data)
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "7.json").write_text(furnished.to_json())
    eps = episodes.load_episodes(str(path))
    assert episodes.dataset_scenes(str(path), eps) == [furnished]


def test_objectnav_on_unseen_categories(tmp_path):
    """--categories unseen: ObjectNav episodes on the object categories outside the GVS prompt list,
    each goal an object of its category with view points; they load back; other tasks and unknown
    categories are refused, naming them."""
    from envs.scene import generate_house, house_seeds

    assert not set(episodes.UNSEEN_CATEGORIES) & set(episodes.GOAL_CATEGORIES)
    out = tmp_path / "objectnav" / "val.json.gz"
    episodes.main(["--task", "objectnav", "--num-episodes", "12", "--num-houses", "2", "--num-rooms", "2",
                   "--categories", "unseen", "--out", str(out)])
    data = json.loads(gzip.open(out, "rt").read())
    eps = episodes.load_episodes(str(out))
    assert len(eps) == 12 and {ep["object_category"] for ep in eps} <= set(episodes.UNSEEN_CATEGORIES)
    scenes = {s: generate_house(s, num_rooms=2) for s in house_seeds("val", 2)}
    for ep in eps:
        goals = data["goals_by_category"][f"{ep['scene_id']}_{ep['object_category']}"]
        cats = {o.object_id: o.category for o in scenes[ep["scene_id"]].objects}
        assert goals and all(cats[g["object_id"]] == ep["object_category"] and g["view_points"] for g in goals)
    with pytest.raises(ValueError, match="'rug'"):
        episodes.generate_dataset("objectnav", list(scenes.values()), 4, categories=("lamp", "rug"))
    with pytest.raises(ValueError, match="ObjectNav only"):
        episodes.generate_dataset("imagenav", list(scenes.values()), 4, categories=("lamp",))
