"""The JAX ray caster against independent references: a float64 NumPy enumeration of surface
crossings per primitive, and `mujoco.mj_ray` on the MJCF that `envs.mjcf.scene_to_mjcf` writes."""
import math

import jax
import mujoco
import numpy as np
import pytest

from envs import render as R
from envs.mjcf import GROUP_AGENT, GROUP_PLANES, GROUP_PROXY, GROUP_VISUAL, scene_to_mjcf
from envs.scene import (COLOR_NAMES, COLORS, MATERIALS, PRIMITIVE_KINDS, Primitive, Room, Scene, SceneObject,
                        generate_house, pack_scene, stack_scenes)

CEILING = 2.6
HFOV = 79.0


# ----------------------------------------------------------------------------------------------
# Small real scenes.

def _prim(kind, pos, size, yaw=0.0, color=(0.7, 0.4, 0.2), material="plastic", object_id=-1):
    return Primitive(kind, tuple(map(float, pos)), float(yaw), tuple(map(float, size)), color, material, object_id)


def _scene(structure, objects_prims=(), rooms=None, seed=0):
    rooms = rooms or (Room(0, "bedroom", (0.0, 0.0, 4.0, 4.0), (0.8, 0.1, 0.1), "plastic", (0.9, 0.9, 0.9), "plastic"),
                      Room(1, "kitchen", (4.0, 0.0, 8.0, 4.0), (0.1, 0.1, 0.8), "plastic", (0.9, 0.9, 0.9), "plastic"))
    objects = tuple(
        SceneObject(i, "chair", "red", "wood", "small", p.pos, p.yaw, ((0, 0, 0), (1, 1, 1)), 0,
                    (Primitive(p.kind, p.pos, p.yaw, p.size, p.color, p.material, i),))
        for i, p in enumerate(objects_prims))
    return Scene(seed, "train", rooms, tuple(structure), objects, CEILING)


def _walls():
    """Two 4 x 4 m rooms side by side, a doorway (y in [1.5, 2.5]) in the wall between them."""
    w = dict(color=(0.85, 0.85, 0.8), material="stone")
    return [_prim("box", (4, 0, 1.3), (4, 0.05, 1.3), **w), _prim("box", (4, 4, 1.3), (4, 0.05, 1.3), **w),
            _prim("box", (0, 2, 1.3), (0.05, 2, 1.3), **w), _prim("box", (8, 2, 1.3), (0.05, 2, 1.3), **w),
            _prim("box", (4, 0.75, 1.3), (0.05, 0.75, 1.3), yaw=math.pi, **w),
            _prim("box", (4, 3.25, 1.3), (0.75, 0.05, 1.3), yaw=math.pi / 2, **w)]


def _random_prim(rng):
    kind = PRIMITIVE_KINDS[rng.integers(4)]
    r = rng.uniform(0.08, 0.45)
    size = {"box": (rng.uniform(0.05, 0.6), rng.uniform(0.05, 0.6), rng.uniform(0.05, 0.6)),
            "cylinder": (r, rng.uniform(0.05, 0.6), 0.0), "sphere": (r, 0.0, 0.0),
            "capsule": (r, rng.uniform(0.05, 0.5), 0.0)}[kind]
    half_z = {"box": size[2], "cylinder": size[1], "sphere": r, "capsule": size[1] + r}[kind]
    z = half_z if rng.random() < 0.5 else rng.uniform(half_z, CEILING - half_z)
    return _prim(kind, (rng.uniform(0.3, 7.7), rng.uniform(0.3, 3.7), z), size, rng.uniform(-math.pi, math.pi),
                 COLORS[COLOR_NAMES[rng.integers(len(COLOR_NAMES))]], MATERIALS[rng.integers(len(MATERIALS))])


def _clutter_house(seed, n=30):
    rng = np.random.default_rng(seed)
    return _scene(_walls(), [_random_prim(rng) for _ in range(n)], seed=seed)


# ----------------------------------------------------------------------------------------------
# Float64 NumPy reference: enumerate every crossing of the ray with each surface patch.

def _roots(a, b, c):
    """Real roots of a t^2 + 2 b t + c = 0."""
    disc = b * b - a * c
    if a == 0 or disc < 0:
        return []
    s = math.sqrt(disc)
    return [(-b - s) / a, (-b + s) / a]


def ref_prim_t(p: Primitive, o, d):
    """Nearest crossing t > T_MIN of o + t d with primitive p, or inf."""
    cy, sy = math.cos(p.yaw), math.sin(p.yaw)
    rot = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])
    o = rot @ (np.asarray(o, float) - np.asarray(p.pos, float))
    d = rot @ np.asarray(d, float)
    at = lambda t: o + t * d
    ts = []
    if p.kind == "box":
        e = np.asarray(p.size, float)
        for i in range(3):
            for s in (-1, 1):
                if d[i] != 0:
                    t = (s * e[i] - o[i]) / d[i]
                    q = at(t)
                    if all(abs(q[j]) <= e[j] + 1e-9 for j in range(3) if j != i):
                        ts.append(t)
    else:
        r, hh = p.size[0], (0.0 if p.kind == "sphere" else p.size[1])
        a, b, c = d[0] ** 2 + d[1] ** 2, o[0] * d[0] + o[1] * d[1], o[0] ** 2 + o[1] ** 2 - r * r
        ts += [t for t in _roots(a, b, c) if abs(at(t)[2]) <= hh]
        if p.kind == "cylinder":
            for s in (-1, 1):
                if d[2] != 0:
                    t = (s * hh - o[2]) / d[2]
                    if at(t)[0] ** 2 + at(t)[1] ** 2 <= r * r:
                        ts.append(t)
        else:
            for s in (-1, 1):
                w = o[2] - s * hh
                ts += [t for t in _roots(d @ d, b + w * d[2], c + w * w) if s * (at(t)[2] - s * hh) >= 0]
    ts = [t for t in ts if t > R.T_MIN]
    return min(ts) if ts else math.inf


def ref_pixel(scene: Scene, o, d, max_depth):
    """(z-depth, primitive index) of one pixel ray d (forward component 1), as the renderer defines."""
    best, idx = math.inf, -1
    for i, p in enumerate(scene.primitives):
        t = ref_prim_t(p, o, d)
        if t < best:
            best, idx = t, i
    for t in ((-o[2] / d[2], (CEILING - o[2]) / d[2]) if d[2] != 0 else ()):
        if R.T_MIN < t < best:
            best, idx = t, -1
    return (best, idx) if best <= max_depth else (max_depth, -1)


def ref_image(scene, o, yaw, pitch, h, w, max_depth=10.0):
    d = np.asarray(R.pixel_rays(yaw, pitch, height=h, width=w, hfov_deg=HFOV), np.float64)
    out = [[ref_pixel(scene, np.asarray(o, float), d[i, j], max_depth) for j in range(w)] for i in range(h)]
    return np.array([[t for t, _ in row] for row in out]), np.array([[k for _, k in row] for row in out])


# ----------------------------------------------------------------------------------------------
# Camera model.

def test_pixel_rays_follow_the_contract():
    yaw, pitch, h, w = 0.7, -0.4, 3, 5
    d = np.asarray(R.pixel_rays(yaw, pitch, height=h, width=w, hfov_deg=HFOV))
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    up = np.cross(right, f)
    assert up[2] > 0  # world-up when level
    tx = math.tan(math.radians(HFOV) / 2)
    for r in range(h):
        for c in range(w):
            u = (2 * (c + 0.5) / w - 1) * tx
            v = (1 - 2 * (r + 0.5) / h) * tx * h / w
            np.testing.assert_allclose(d[r, c], f + u * right + v * up, atol=1e-6)
    # Row 0 looks higher than the last row; column 0 lies to the left (+90 deg of yaw).
    assert d[0, 2, 2] > d[-1, 2, 2]
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    assert d[1, 0] @ left > d[1, -1] @ left


# ----------------------------------------------------------------------------------------------
# Single primitives against the NumPy reference (one compiled program: P = 1, 16 x 16).

SINGLES = [
    _prim("box", (0, 0, 1.2), (0.5, 0.3, 0.4), yaw=0.6),
    _prim("cylinder", (0, 0, 1.2), (0.4, 0.5, 0)),
    _prim("sphere", (0, 0, 1.2), (0.5, 0, 0)),
    _prim("capsule", (0, 0, 1.2), (0.3, 0.4, 0)),
]


@pytest.mark.parametrize("prim", SINGLES, ids=[p.kind for p in SINGLES])
def test_single_primitive_matches_numpy(prim):
    """Cameras outside (all around, above, below), inside, and looking away; includes cap hits."""
    rng = np.random.default_rng(1)
    scene = _scene([prim], rooms=(Room(0, "office", (-5, -5, 5, 5), (0.5, 0.5, 0.5), "wood", (1, 1, 1), "wood"),))
    poses = [((0.0, 0.0, 1.2), 0.3, 0.2)]                                   # inside
    poses += [((0.0, 0.0, 2.4), 0.0, -1.4), ((0.0, 0.0, 0.1), 1.0, 1.4)]    # above / below: caps
    for _ in range(5):
        a = rng.uniform(-math.pi, math.pi)
        o = (1.6 * math.cos(a), 1.6 * math.sin(a), rng.uniform(0.3, 2.2))
        yaw = math.atan2(-o[1], -o[0]) + rng.uniform(-0.3, 0.3)
        poses.append((o, yaw + (math.pi if _ == 0 else 0.0), math.atan2(1.2 - o[2], 1.6)))
    hits = 0
    for o, yaw, pitch in poses:
        depth, ids = R.cast_rays(scene, np.asarray(o, np.float32), np.float32(yaw), np.float32(pitch),
                                 height=16, width=16, hfov_deg=HFOV)
        ref_d, ref_i = ref_image(scene, o, yaw, pitch, 16, 16)
        np.testing.assert_array_equal(np.asarray(ids), ref_i, err_msg=f"pose {o} {yaw} {pitch}")
        np.testing.assert_allclose(np.asarray(depth), ref_d, atol=2e-4, err_msg=f"pose {o} {yaw} {pitch}")
        hits += (ref_i == 0).sum()
    assert hits > 0.15 * len(poses) * 16 * 16


def _one_ray(prim, o, direction):
    """Depth and id of the single pixel (1 x 1 image) whose ray is exactly `direction` (unit)."""
    yaw, pitch = math.atan2(direction[1], direction[0]), math.asin(direction[2])
    scene = _scene([prim], rooms=(Room(0, "office", (-5, -5, 5, 5), (0.5, 0.5, 0.5), "wood", (1, 1, 1), "wood"),))
    depth, ids = R.cast_rays(scene, np.asarray(o, np.float32), np.float32(yaw), np.float32(pitch),
                             height=1, width=1, hfov_deg=HFOV, max_depth=20.0)
    return float(depth[0, 0]), int(ids[0, 0])


def test_single_rays_grazing_behind_inside_and_caps():
    box, cyl, sph, cap = SINGLES
    # Grazing: a horizontal ray passing 1 mm inside / outside the sphere's silhouette.
    assert _one_ray(sph, (-3, 0.499, 1.2), (1, 0, 0))[1] == 0
    assert _one_ray(sph, (-3, 0.501, 1.2), (1, 0, 0))[1] == -1
    # Primitive behind the camera: not seen (the ray goes to the far wall-less floor/ceiling: miss).
    assert _one_ray(box, (3, 0, 1.2), (1, 0, 0)) == (20.0, -1)
    # From inside: the exit crossing.
    np.testing.assert_allclose(_one_ray(cyl, (0, 0, 1.2), (1, 0, 0))[0], 0.4, atol=1e-5)
    np.testing.assert_allclose(_one_ray(sph, (0.1, 0, 1.2), (-1, 0, 0))[0], 0.6, atol=1e-5)
    # Capsule caps: straight down onto the top of the upper hemisphere, and slanted onto it.
    np.testing.assert_allclose(_one_ray(cap, (0, 0, 2.5), (0, 0, -1))[0], 2.5 - (1.2 + 0.4 + 0.3), atol=1e-5)
    d = np.array([0.6, 0.0, -0.8])
    o = np.array([-1.0, 0.1, 2.6])
    np.testing.assert_allclose(_one_ray(cap, o, d)[0], ref_prim_t(cap, o, d), atol=1e-5)
    # Cylinder flat cap versus the box's top face.
    np.testing.assert_allclose(_one_ray(cyl, (0.2, 0.1, 2.5), (0, 0, -1))[0], 2.5 - 1.7, atol=1e-5)
    np.testing.assert_allclose(_one_ray(box, (0.1, 0.1, 2.5), (0, 0, -1))[0], 2.5 - 1.6, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Houses: strategies agree, batching, padding, shading.

@pytest.fixture(scope="module")
def houses():
    return [_clutter_house(s) for s in (11, 12)]


def _free_poses(scene, n, rng, margin=0.3):
    """n camera poses in free space: inside a room, outside every primitive's box + margin."""
    boxes = []
    for p in scene.primitives:
        ext = {"box": None, "cylinder": (p.size[0], p.size[0], p.size[1]), "sphere": (p.size[0],) * 3,
               "capsule": (p.size[0], p.size[0], p.size[1] + p.size[0])}[p.kind]
        if ext is None:
            c, s = abs(math.cos(p.yaw)), abs(math.sin(p.yaw))
            ext = (c * p.size[0] + s * p.size[1], s * p.size[0] + c * p.size[1], p.size[2])
        boxes.append((np.asarray(p.pos) - ext - margin, np.asarray(p.pos) + ext + margin))
    poses = []
    while len(poses) < n:
        room = scene.rooms[rng.integers(len(scene.rooms))]
        x0, y0, x1, y1 = room.rect
        o = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(0.3, 2.2)])
        if not any(np.all(o > lo) and np.all(o < hi) for lo, hi in boxes):
            poses.append((o, rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(-60, 60))))
    return poses


def _batch(houses, n_per, seed):
    rng = np.random.default_rng(seed)
    idx, pos, yaw, pitch = [], [], [], []
    for s, h in enumerate(houses):
        for o, y, p in _free_poses(h, n_per, rng):
            idx.append(s), pos.append(o), yaw.append(y), pitch.append(p)
    return (np.array(idx, np.int32), np.array(pos, np.float32), np.array(yaw, np.float32),
            np.array(pitch, np.float32))


def test_strategies_agree_and_batched_equals_unbatched(houses):
    packed = stack_scenes(houses)
    cams = _batch(houses, 3, seed=5)
    kw = dict(height=32, width=32, hfov_deg=HFOV, return_ids=True)
    rgb, depth, ids = (np.asarray(x) for x in R.render_batch(packed, *cams, **kw))
    # Shading is a function of the depth pass's (t, index), so comparing depth passes suffices.
    # budget 0.05 work chunks per tile overflows: the culling falls back to brute force.
    for method, extra in (("cull", {}), ("brute", {}), ("scan", dict(chunk=16)), ("cull", dict(k=3, budget=0.05))):
        other = R.render_depth_batch(packed, *cams, method=method, **extra, **kw)
        np.testing.assert_array_equal(np.asarray(other[1]), ids, err_msg=method)
        np.testing.assert_allclose(np.asarray(other[0]), depth, atol=1e-4, err_msg=method)
    b = 4
    one = R.render(houses[cams[0][b]], cams[1][b], cams[2][b], cams[3][b], **kw)
    np.testing.assert_array_equal(np.asarray(one[2]), ids[b])
    np.testing.assert_allclose(np.asarray(one[1]), depth[b], atol=1e-4)
    np.testing.assert_allclose(np.asarray(one[0]), rgb[b], atol=1e-3)
    # The depth pass of the whole batch against the NumPy reference, a few pixels each.
    rows = np.random.default_rng(0).integers(0, 32, (len(cams[0]), 6, 2))
    for i, (s, o, y, p) in enumerate(zip(*cams)):
        d = np.asarray(R.pixel_rays(y, p, height=32, width=32, hfov_deg=HFOV), np.float64)
        for r, c in rows[i]:
            t, k = ref_pixel(houses[s], o.astype(float), d[r, c], 10.0)
            assert ids[i, r, c] == k and abs(depth[i, r, c] - t) < 2e-4, (i, r, c)
    assert np.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
    assert depth.dtype == np.float32 and rgb.dtype == np.float32 and ids.dtype == np.int32


def test_padding_is_never_hit(houses):
    scene = houses[0]
    n = len(scene.primitives)
    packed = pack_scene(scene, max_primitives=n + 6)
    # Padding slots (kind -1) carry a huge box around the cameras: still never hit.
    packed = packed.replace(size=packed.size.copy(), pos=packed.pos.copy())
    packed.size[n:] = 50.0
    packed.pos[n:] = (4.0, 2.0, 1.3)
    stacked = jax.tree.map(lambda x: np.asarray(x)[None], packed)
    cams = _batch([scene], 2, seed=7)
    for method in ("cull", "brute"):
        depth, ids = (np.asarray(x) for x in R.render_depth_batch(
            stacked, *cams, height=8, width=8, hfov_deg=HFOV, return_ids=True, method=method))
        for i, (o, y, p) in enumerate(zip(*cams[1:])):
            ref_d, ref_i = ref_image(scene, o, y, p, 8, 8)
            np.testing.assert_array_equal(ids[i], ref_i, err_msg=method)
            np.testing.assert_allclose(depth[i], ref_d, atol=2e-4, err_msg=method)


def test_floor_takes_the_room_colour_and_misses_are_max_depth():
    """Room 0 has a red floor, room 1 a blue one (plastic: untextured); no walls, no ceiling in
    reach of a level camera looking along the house, so far pixels are misses."""
    scene = _scene([_prim("sphere", (6.0, 2.0, 1.0), (0.3, 0, 0))])
    kw = dict(height=24, width=24, hfov_deg=HFOV, max_depth=6.0, return_ids=True)
    rgb, depth, ids = (np.asarray(x) for x in R.render(scene, np.float32([1.0, 2.0, 1.0]), 0.0, -0.5, **kw))
    d = np.asarray(R.pixel_rays(0.0, -0.5, height=24, width=24, hfov_deg=HFOV))
    hit_x, hit_y = 1.0 + depth * d[..., 0], 2.0 + depth * d[..., 1]
    floor = (ids == -1) & (depth < 6.0) & (d[..., 2] < 0)
    in_house = (hit_y > 0.05) & (hit_y < 3.95)
    red, blue = floor & in_house & (hit_x < 3.9), floor & in_house & (hit_x > 4.1)
    gray = floor & ((hit_y < -0.05) | (hit_y > 4.05))
    assert red.sum() > 20 and blue.sum() > 5 and gray.sum() > 5
    assert (rgb[red][:, 0] > 2 * rgb[red][:, 2]).all() and (rgb[blue][:, 2] > 2 * rgb[blue][:, 0]).all()
    assert np.ptp(rgb[gray], axis=1).max() < 0.02
    # The floor is the plane z = 0: depth * d_z = -camera height.
    np.testing.assert_allclose((depth * d[..., 2])[floor], -1.0, atol=1e-5)
    miss = depth == 6.0
    assert miss.any() and (ids[miss] == -1).all()
    np.testing.assert_allclose(rgb[miss], np.broadcast_to(R.BACKGROUND, rgb[miss].shape), atol=1e-6)
    assert (ids == 0).any()


def test_every_material_shades_differently():
    """A box per material, same colour: the pixels of each differ from those of every other."""
    prims = [_prim("box", (3.0, -2.1 + 0.6 * i, 1.3), (0.05, 0.28, 1.0), color=(0.6, 0.6, 0.6), material=m)
             for i, m in enumerate(MATERIALS)]
    scene = _scene(prims, rooms=(Room(0, "office", (-5, -5, 5, 5), (0.5, 0.5, 0.5), "wood", (1, 1, 1), "wood"),))
    rgb, _, ids = (np.asarray(x) for x in R.render(scene, np.float32([0.0, 0.0, 1.3]), 0.0, 0.0, height=64,
                                                    width=64, hfov_deg=100.0, return_ids=True))
    stats = []
    for i in range(len(MATERIALS)):
        px = rgb[ids == i]
        assert len(px) > 20, MATERIALS[i]
        stats.append(np.concatenate([px.mean(0), px.std(0)]))
    stats = np.array(stats)
    gaps = np.abs(stats[:, None] - stats[None]).max(-1) + np.eye(len(MATERIALS))
    assert gaps.min() > 0.005, gaps


def test_bad_input_is_named_before_compiling(houses):
    packed = stack_scenes(houses)
    cams = _batch(houses, 1, seed=1)
    kw = dict(height=8, width=8, hfov_deg=HFOV)
    with pytest.raises(ValueError, match="position"):
        R.render_batch(packed, cams[0], cams[1][:, :2], cams[2], cams[3], **kw)
    with pytest.raises(ValueError, match="method"):
        R.render_batch(packed, *cams, method="bvh", **kw)
    with pytest.raises(ValueError, match="hfov_deg"):
        R.render_batch(packed, *cams, height=8, width=8, hfov_deg=180.0)
    with pytest.raises(ValueError, match="kind"):
        R.render_batch(pack_scene(houses[0]), *cams, **kw)


# ----------------------------------------------------------------------------------------------
# mujoco.mj_ray on the MJCF of the same house.

def _mj_image(model, data, o, yaw, pitch, h, w, max_depth):
    """z-depth and primitive index per pixel from mj_ray over visual geoms and the planes."""
    d = np.asarray(R.pixel_rays(yaw, pitch, height=h, width=w, hfov_deg=HFOV), np.float64)
    group = np.zeros(6, np.uint8)
    group[[GROUP_VISUAL, GROUP_PLANES]] = 1
    assert not group[GROUP_AGENT] and not group[GROUP_PROXY]
    prim_of = {}
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        prim_of[g] = int(name[5:]) if name.startswith("prim_") else -1
    depth, ids = np.full((h, w), max_depth), np.full((h, w), -1)
    geom = np.zeros(1, np.int32)
    for r in range(h):
        for c in range(w):
            norm = np.linalg.norm(d[r, c])
            dist = mujoco.mj_ray(model, data, o.astype(np.float64), d[r, c] / norm, group, 1, -1, geom)
            z = dist / norm                      # along the unit direction -> along d (= z-depth)
            if dist >= 0 and z <= max_depth:
                depth[r, c], ids[r, c] = z, prim_of[int(geom[0])]
    return depth, ids


@pytest.mark.parametrize("kind", ["clutter", "generated"])
def test_matches_mujoco_mj_ray(kind, houses):
    """Random free-space cameras (outside every primitive's box + 0.3 m, pitch within +-60 deg)."""
    if kind == "generated":
        houses = [generate_house(3, num_rooms=2), generate_house(8, num_rooms=3)]
    size, n_per = 32, 4
    packed = stack_scenes(houses)
    cams = _batch(houses, n_per, seed=3)
    depth, ids = (np.asarray(x) for x in R.render_depth_batch(packed, *cams, height=size, width=size,
                                                               hfov_deg=HFOV, return_ids=True))
    models = [mujoco.MjModel.from_xml_string(scene_to_mjcf(h)) for h in houses]
    datas = [mujoco.MjData(m) for m in models]
    for m, d in zip(models, datas):
        mujoco.mj_forward(m, d)
    ok_depth = ok_ids = 0
    for i, (s, o, y, p) in enumerate(zip(*cams)):
        ref_d, ref_i = _mj_image(models[s], datas[s], o, y, p, size, size, 10.0)
        ok_depth += (np.abs(depth[i] - ref_d) <= 0.01).sum()
        ok_ids += (ids[i] == ref_i).sum()
    total = depth.size
    assert ok_depth >= 0.995 * total and ok_ids >= 0.995 * total, (ok_depth / total, ok_ids / total)
    assert (ids >= 0).mean() > 0.3          # primitives, not only floor and ceiling, were compared
