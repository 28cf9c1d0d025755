"""Procedural houses (envs.scene.generate_house) checked against independent references: a raster
of every primitive for reachability, a separating-axis test for overlaps, hand-written bounds."""
import collections
import json

import chex
import numpy as np
import pytest
import scipy.ndimage

from envs import scene as S

CELL, RADIUS, AGENT_HEIGHT = 0.05, 0.18, 0.88
SEEDS = list(range(10))


@pytest.fixture(scope="module")
def houses():
    """Ten default houses, plus the smallest and largest room counts."""
    out = {seed: S.generate_house(seed) for seed in SEEDS}
    out["two"] = S.generate_house(11, num_rooms=2)
    out["eight"] = S.generate_house(12, num_rooms=8)
    return out


# -- independent geometry ------------------------------------------------------------------------


def bottom(p):
    if p.kind == "box":
        return p.pos[2] - p.size[2]
    if p.kind == "cylinder":
        return p.pos[2] - p.size[1]
    if p.kind == "sphere":
        return p.pos[2] - p.size[0]
    return p.pos[2] - p.size[1] - p.size[0]


def aabb(p):
    """World bounds of one primitive, written out per kind."""
    x, y, z = p.pos
    if p.kind == "box":
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        hx, hy = p.size[0], p.size[1]
        corners = [(x + c * a - s * b, y + s * a + c * b) for a in (-hx, hx) for b in (-hy, hy)]
        xs, ys = zip(*corners)
        return (min(xs), min(ys), z - p.size[2]), (max(xs), max(ys), z + p.size[2])
    r = p.size[0]
    hz = {"cylinder": p.size[1], "sphere": r, "capsule": p.size[1] + r}[p.kind]
    return (x - r, y - r, z - hz), (x + r, y + r, z + hz)


def covers(p, x, y):
    """Whether primitive p's floor shape covers the points (x, y) (arrays)."""
    dx, dy = x - p.pos[0], y - p.pos[1]
    if p.kind == "box":
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        return (np.abs(c * dx + s * dy) <= p.size[0]) & (np.abs(-s * dx + c * dy) <= p.size[1])
    return dx * dx + dy * dy <= p.size[0] ** 2


def rect_corners(cx, cy, hx, hy, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[cx + c * a - s * b, cy + s * a + c * b] for a in (-hx, hx) for b in (-hy, hy)])


def rects_intersect(a, b):
    """Separating-axis test of two yawed rectangles (cx, cy, hx, hy, yaw)."""
    ca, cb = rect_corners(*a), rect_corners(*b)
    for yaw in (a[4], b[4]):
        for axis in ((np.cos(yaw), np.sin(yaw)), (-np.sin(yaw), np.cos(yaw))):
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def object_rect(obj, shrink=1e-3):
    """Footprint of an object: its primitives' extent in the object's own yawed frame."""
    c, s = np.cos(obj.yaw), np.sin(obj.yaw)
    pts = []
    for p in obj.primitives:
        if p.kind == "box":
            pts += list(rect_corners(p.pos[0], p.pos[1], p.size[0], p.size[1], p.yaw))
        else:
            r = p.size[0]
            pts += [(p.pos[0] + r * u, p.pos[1] + r * v) for u, v in ((c, s), (-c, -s), (-s, c), (s, -c))]
    d = np.array(pts) - np.array(obj.position[:2])
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    lo, hi = local.min(0), local.max(0)
    mid = (lo + hi) / 2
    centre = np.array(obj.position[:2]) + [c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]]
    return (centre[0], centre[1], (hi - lo)[0] / 2 - shrink, (hi - lo)[1] / 2 - shrink, obj.yaw)


def shared_walls(rooms):
    """(i, j, horizontal, line, a, b) for every pair of rooms whose rectangles share a wall."""
    out = []
    for i, ri in enumerate(rooms):
        for j, rj in enumerate(rooms[i + 1:], i + 1):
            a, b = ri.rect, rj.rect
            for horizontal, (lo, hi, u0, u1) in ((False, (0, 2, 1, 3)), (True, (1, 3, 0, 2))):
                for line in {a[hi], a[lo]}:
                    if np.isclose(line, b[lo] if line == a[hi] else b[hi]):
                        s, e = max(a[u0], b[u0]), min(a[u1], b[u1])
                        if e > s + 1e-6:
                            out.append((i, j, horizontal, line, s, e))
    return out


def doorways(scene):
    """Openings in shared walls: (i, j, midpoint (x, y), width) from the wall primitives alone."""
    walls = [p for p in scene.structure if bottom(p) < AGENT_HEIGHT]
    out = []
    for i, j, horizontal, line, a, b in shared_walls(scene.rooms):
        t = np.arange(a + CELL / 4, b, CELL / 2)
        x, y = (t, np.full_like(t, line)) if horizontal else (np.full_like(t, line), t)
        blocked = np.zeros(t.shape, bool)
        for p in walls:
            blocked |= covers(p, x, y)
        labels, n = scipy.ndimage.label(~blocked)
        for k in range(1, n + 1):
            run = t[labels == k]
            mid = (run[0] + run[-1]) / 2
            out.append((i, j, (mid, line) if horizontal else (line, mid), run[-1] - run[0]))
    return out


def free_grid(scene):
    """Cells an agent of RADIUS can stand on: inside a room, away from every primitive that
    reaches below AGENT_HEIGHT. Returns (free (H, W), x0, y0)."""
    bx0, by0, bx1, by1 = scene.bounds
    xs = np.arange(bx0 - 0.2 + CELL / 2, bx1 + 0.2, CELL)
    ys = np.arange(by0 - 0.2 + CELL / 2, by1 + 0.2, CELL)
    X, Y = np.meshgrid(xs, ys)
    inside = np.zeros(X.shape, bool)
    for r in scene.rooms:
        inside |= (X >= r.rect[0]) & (X <= r.rect[2]) & (Y >= r.rect[1]) & (Y <= r.rect[3])
    blocked = ~inside
    for p in scene.primitives:
        if bottom(p) < AGENT_HEIGHT:
            blocked |= covers(p, X, Y)
    clear = scipy.ndimage.distance_transform_edt(~blocked) * CELL > RADIUS + CELL / 2
    return clear, xs[0], ys[0]


# -- tests ---------------------------------------------------------------------------------------


def test_deterministic_and_seed_dependent():
    a, b, c = S.generate_house(7), S.generate_house(7), S.generate_house(8)
    assert a.to_json() == b.to_json()
    assert a.to_json() != c.to_json()


def test_json_round_trip_is_exact(houses):
    for s in houses.values():
        text = s.to_json()
        back = S.Scene.from_json(text)
        assert back == s
        assert back.to_json() == text


def test_room_counts_sizes_and_tiling(houses):
    assert len(houses["two"].rooms) == 2 and len(houses["eight"].rooms) == 8
    for n in (3, 5, 7):
        assert len(S.generate_house(100 + n, num_rooms=n).rooms) == n
    for seed in SEEDS:
        assert 3 <= len(houses[seed].rooms) <= 6
    for s in houses.values():
        rects = np.array([r.rect for r in s.rooms])
        x0, y0, x1, y1 = s.bounds
        area = ((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])).sum()
        assert area == pytest.approx((x1 - x0) * (y1 - y0))      # no holes ...
        for i in range(len(rects)):                              # ... and no overlaps
            for j in range(i + 1, len(rects)):
                w = min(rects[i, 2], rects[j, 2]) - max(rects[i, 0], rects[j, 0])
                h = min(rects[i, 3], rects[j, 3]) - max(rects[i, 1], rects[j, 1])
                assert min(w, h) <= 1e-6
        for r in s.rooms:
            assert r.room_type in S.ROOM_TYPES
            short, long = sorted((r.rect[2] - r.rect[0], r.rect[3] - r.rect[1]))
            if r.room_type == "hallway":
                assert 1.3 <= short <= 1.9
            else:
                assert 2.5 - 1e-6 <= short and long <= 6.5 + 1e-6


def test_walls_are_structure_with_room_colours(houses):
    for s in houses.values():
        wall_colors = {r.wall_color for r in s.rooms}
        assert all(p.object_id == S.STRUCTURE and p.kind == "box" for p in s.structure)
        assert all(p.color in wall_colors and p.material in S.MATERIALS for p in s.structure)
        heights = [aabb(p)[1][2] for p in s.structure]
        assert max(heights) == pytest.approx(s.ceiling_height)


def test_every_room_reachable_through_doorways(houses):
    for key, s in houses.items():
        doors = doorways(s)
        assert all(w >= 0.9 - CELL for *_, w in doors), key
        # The doorways alone join all rooms ...
        parent = list(range(len(s.rooms)))

        def find(i):
            while parent[i] != i:
                i = parent[i]
            return i
        for i, j, _, _ in doors:
            parent[find(i)] = find(j)
        assert len({find(i) for i in range(len(s.rooms))}) == 1, key
        # ... and an agent of radius 0.18 m gets from every doorway to every other, through a free
        # region that covers a good part of every room.
        free, gx, gy = free_grid(s)
        labels, _ = scipy.ndimage.label(free)
        ids = {labels[int(round((y - gy) / CELL)), int(round((x - gx) / CELL))] for _, _, (x, y), _ in doors}
        assert len(ids) == 1 and 0 not in ids, (key, ids)
        main = labels == ids.pop()
        X = gx + CELL * np.arange(free.shape[1])[None, :]
        Y = gy + CELL * np.arange(free.shape[0])[:, None]
        for r in s.rooms:
            inside = (X > r.rect[0]) & (X < r.rect[2]) & (Y > r.rect[1]) & (Y < r.rect[3])
            assert (main & inside).sum() >= 0.25 * inside.sum(), (key, r.room_type)


def floor_distance(p, x, y):
    """Distance (m) from the point (x, y) to primitive p's floor shape; 0 inside."""
    dx, dy = x - p.pos[0], y - p.pos[1]
    if p.kind == "box":
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        ox = max(abs(c * dx + s * dy) - p.size[0], 0.0)
        oy = max(abs(-s * dx + c * dy) - p.size[1], 0.0)
        return float(np.hypot(ox, oy))
    return max(float(np.hypot(dx, dy)) - p.size[0], 0.0)


def test_doorway_zones_are_clear(houses):
    for key, s in houses.items():
        low = [p for o in s.objects if o.category != "window" for p in o.primitives if bottom(p) < AGENT_HEIGHT]
        for i, j, (x, y), _ in doorways(s):
            nearest = min(floor_distance(p, x, y) for p in low)
            assert nearest >= 0.5, (key, i, j, nearest)


def structure_at(scene, x, y, z0, z1):
    """Structure primitives covering the point (x, y) somewhere between heights z0 and z1."""
    return [p for p in scene.structure if covers(p, x, y) and aabb(p)[0][2] < z1 and aabb(p)[1][2] > z0]


def test_windows_are_glass_in_exterior_wall_openings(houses):
    n = 0
    for key, s in houses.items():
        x0, y0, x1, y1 = s.bounds
        for w in (o for o in s.objects if o.category == "window"):
            n += 1
            (pane,) = w.primitives
            x, y, _ = pane.pos
            lo, hi = aabb(pane)[0][2], aabb(pane)[1][2]
            assert pane.material == "glass" and pane.color[2] > pane.color[0]         # light blue
            assert min(abs(x - x0), abs(x - x1), abs(y - y0), abs(y - y1)) < 1e-6, key  # on the outline
            assert not structure_at(s, x, y, lo + 0.01, hi - 0.01), key                 # an opening ...
            assert structure_at(s, x, y, 0.0, lo) and structure_at(s, x, y, hi, s.ceiling_height), key
            assert w.position[2] == pytest.approx(lo)                                   # ... from sill to head
    assert n >= len(houses)


def test_doorways_have_lintels(houses):
    for key, s in houses.items():
        for *_, (x, y), _ in doorways(s):
            assert not structure_at(s, x, y, 0.0, 2.0), key
            assert structure_at(s, x, y, 2.2, s.ceiling_height), key


def test_size_attribute_scales_instances():
    width = collections.defaultdict(list)
    for seed in range(12):
        for o in S.generate_house(seed).objects:
            axis_aligned = abs(np.sin(2 * o.yaw)) < 1e-5      # bbox = footprint
            if o.category in ("chair", "toilet") and axis_aligned:
                width[(o.category, o.size)].append(min(np.subtract(o.bbox[1], o.bbox[0])[:2]))
            if o.category == "plant":
                width[(o.category, o.size)].append(max(p.size[0] for p in o.primitives if p.kind == "cylinder"))
    for cat in ("chair", "toilet", "plant"):
        small, medium, large = (width[(cat, size)] for size in ("small", "medium", "large"))
        assert small and medium and large, cat
        assert max(small) < min(medium) and max(medium) < min(large), cat


def test_no_footprint_overlaps(houses):
    for key, s in houses.items():
        floor = [o for o in s.objects if o.position[2] == 0.0]
        rects = [object_rect(o) for o in floor]
        for a in range(len(floor)):
            for b in range(a + 1, len(floor)):
                assert not rects_intersect(rects[a], rects[b]), (key, floor[a].category, floor[b].category)
        walls = [(p.pos[0], p.pos[1], p.size[0] - 1e-3, p.size[1] - 1e-3, p.yaw) for p in s.structure
                 if bottom(p) < AGENT_HEIGHT]
        for o, r in zip(floor, rects):
            if o.category != "window":
                assert not any(rects_intersect(r, w) for w in walls), (key, o.category)
                room = s.rooms[o.room_id].rect
                c = rect_corners(*r)
                assert (c[:, 0] > room[0]).all() and (c[:, 0] < room[2]).all(), (key, o.category)
                assert (c[:, 1] > room[1]).all() and (c[:, 1] < room[3]).all(), (key, o.category)


def test_raised_objects_stand_on_another_object(houses):
    for key, s in houses.items():
        for o in s.objects:
            if o.position[2] == 0.0 or o.category == "window":
                continue
            x, y, z = o.position
            under = [u for u in s.objects if u is not o and abs(u.bbox[1][2] - z) < 1e-3
                     and u.bbox[0][0] <= x <= u.bbox[1][0] and u.bbox[0][1] <= y <= u.bbox[1][1]]
            assert under, (key, o.category)
            assert o.bbox[0][2] == pytest.approx(o.position[2], abs=1e-3)


def test_object_attributes_and_bounds(houses):
    for s in houses.values():
        for i, o in enumerate(s.objects):
            assert o.object_id == i and all(p.object_id == i for p in o.primitives)
            assert o.category in S.OBJECT_CATEGORIES
            assert o.color in S.COLORS and o.material in S.MATERIALS and o.size in ("small", "medium", "large")
            lo = np.min([aabb(p)[0] for p in o.primitives], 0)
            hi = np.max([aabb(p)[1] for p in o.primitives], 0)
            np.testing.assert_allclose(o.bbox, [lo, hi], atol=1e-6)
            x0, y0, x1, y1 = s.rooms[o.room_id].rect
            assert x0 - 0.06 <= o.position[0] <= x1 + 0.06 and y0 - 0.06 <= o.position[1] <= y1 + 0.06
            assert o.bbox[1][2] <= s.ceiling_height
            for p in o.primitives:
                assert p.kind in S.PRIMITIVE_KINDS and all(0.0 <= c <= 1.0 for c in p.color)
                assert min(p.size) > 0 if p.kind == "box" else p.size[0] > 0
            assert len(o.primitives) >= (1 if o.category == "window" else 2)


def test_goal_categories_look_like_themselves(houses):
    seen = collections.defaultdict(list)
    for s in houses.values():
        for o in s.objects:
            seen[o.category].append(o)

    def kinds(o):
        return collections.Counter(p.kind for p in o.primitives)
    for chair in seen["chair"]:
        assert len(chair.primitives) == 6                     # seat, four legs, backrest
        legs = [p for p in chair.primitives if aabb(p)[0][2] == pytest.approx(0.0, abs=1e-4)]
        assert len(legs) == 4
    for bed in seen["bed"]:
        assert len(bed.primitives) >= 4 and any(p.color == (0.95, 0.95, 0.93) for p in bed.primitives)
    for plant in seen["plant"]:
        k = kinds(plant)
        assert k["cylinder"] >= 2 and k["sphere"] >= 2 and k["capsule"] == 1
        spheres = [p for p in plant.primitives if p.kind == "sphere"]
        assert all(p.color[1] > p.color[0] and p.color[1] > p.color[2] for p in spheres)   # green
    for toilet in seen["toilet"]:
        assert kinds(toilet)["cylinder"] >= 1 and kinds(toilet)["box"] >= 1
    for tv in seen["tv_monitor"]:
        assert any(max(p.color) < 0.1 and p.material == "glass" for p in tv.primitives)  # dark screen
    for sofa in seen["sofa"]:
        assert len(sofa.primitives) >= 5
    for window in seen["window"]:
        assert window.material == "glass" and len(window.primitives) == 1


def test_category_coverage(houses):
    cats = collections.Counter(o.category for seed in SEEDS for o in houses[seed].objects)
    assert len(cats) >= 15, cats
    assert all(cats[c] > 0 for c in S.GOAL_CATEGORIES), cats


def test_same_category_instances_differ_in_attributes():
    for seed in range(30):
        s = S.generate_house(seed, num_rooms=3 + seed % 4)
        by_cat = collections.defaultdict(set)
        for o in s.objects:
            if o.category != "window":
                by_cat[o.category].add((o.color, o.material))
        assert max(len(v) for v in by_cat.values()) >= 2, seed


def test_primitive_counts_and_density():
    small = [len(S.generate_house(s, num_rooms=2).primitives) for s in range(20)]
    assert np.median(small) < 60
    assert max(len(S.generate_house(s, num_rooms=2, furniture_density=0.0).primitives) for s in range(20)) < 60
    mid = [len(S.generate_house(s, num_rooms=5).primitives) for s in range(8)]
    assert 90 <= np.median(mid) <= 200
    sparse = S.generate_house(3, furniture_density=0.0)
    dense = S.generate_house(3, furniture_density=1.0)
    assert len(sparse.objects) < len(dense.objects)
    assert [r.rect for r in sparse.rooms] == [r.rect for r in dense.rooms]


def test_splits_are_disjoint_and_enforced():
    ranges = sorted(S.SPLIT_SEEDS.values(), key=lambda r: r.start)
    assert all(r.step == 1 and len(r) >= 100_000 for r in ranges)
    assert all(a.stop <= b.start for a, b in zip(ranges[:-1], ranges[1:]))
    assert S.split_of(0) == "train" and S.split_of(1_000_000) == "val" and S.split_of(1_199_999) == "test"
    assert S.house_seeds("val", 3) == [1_000_000, 1_000_001, 1_000_002]
    assert S.house_seeds("test", 2, offset=5) == [1_100_005, 1_100_006]
    assert S.generate_house(1_100_005).split == "test"
    assert S.generate_house(4, split="train").split == "train"
    with pytest.raises(ValueError, match="1200000"):
        S.generate_house(1_200_000)
    with pytest.raises(ValueError, match="-1"):
        S.split_of(-1)
    with pytest.raises(ValueError, match="val"):
        S.generate_house(5, split="val")
    with pytest.raises(ValueError, match="dev"):
        S.house_seeds("dev", 1)
    with pytest.raises(ValueError, match="offset"):
        S.house_seeds("test", 10, offset=99_995)


def test_options_are_validated():
    with pytest.raises(TypeError, match="wall_height"):
        S.generate_house(1, wall_height=3.0)
    with pytest.raises(ValueError, match="num_rooms"):
        S.generate_house(1, num_rooms=9)
    with pytest.raises(ValueError, match="num_rooms"):
        S.generate_house(1, num_rooms=1)
    with pytest.raises(ValueError, match="furniture_density"):
        S.generate_house(1, furniture_density=1.5)
    with pytest.raises(ValueError, match="max_primitives=10"):
        S.generate_house(1, max_primitives=10)
    with pytest.raises(ValueError, match="seed"):
        S.generate_house("1")
    assert len(S.generate_house(1, max_primitives=10_000).primitives) > 10


def _edited(scene, path, value):
    d = json.loads(scene.to_json())
    node = d
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return json.dumps(d)


@pytest.mark.parametrize("path, value, message", [
    (("rooms",), KeyError, "missing field 'rooms'"),
    (("objects", 0, "category"), "unicorn", r"objects\[0\].category"),
    (("objects", 1, "color"), "mauve", r"objects\[1\].color"),
    (("objects", 0, "size"), "huge", r"objects\[0\].size"),
    (("objects", 0, "position"), "here", r"objects\[0\].position"),
    (("objects", 0, "bbox"), [[0, 0], [1, 1]], r"objects\[0\].bbox"),
    (("objects", 0, "object_id"), 5, r"objects\[0\].object_id"),
    (("objects", 0, "room_id"), 99, r"objects\[0\].room_id"),
    (("objects", 0, "primitives", 0, "kind"), "cone", r"objects\[0\].primitives\[0\].kind"),
    (("objects", 0, "primitives", 0, "object_id"), -1, r"objects\[0\].primitives\[0\].object_id"),
    (("structure", 2, "material"), "cheese", r"structure\[2\].material"),
    (("structure", 2, "pos"), [0, 0], r"structure\[2\].pos"),
    (("structure", 2, "yaw"), "north", r"structure\[2\].yaw"),
    (("structure", 2, "color"), [0, 0, True], r"structure\[2\].color"),
    (("structure", 0, "size"), KeyError, r"structure\[0\] is missing field 'size'"),
    (("rooms", 0, "room_type"), "ballroom", r"rooms\[0\].room_type"),
    (("rooms", 1, "rect"), [3, 0, 1, 2], r"rooms\[1\].rect"),
    (("rooms", 0, "extra"), 1, r"rooms\[0\] has unknown field"),
    (("seed",), 1.5, "seed"),
    (("split",), "dev", "split"),
])
def test_bad_json_names_the_field(houses, path, value, message):
    with pytest.raises(ValueError, match=message):
        S.Scene.from_json(_edited(houses[0], path, value))


def test_not_json():
    with pytest.raises(ValueError, match="not valid JSON"):
        S.Scene.from_json("{rooms:")
    with pytest.raises(ValueError, match="top level"):
        S.Scene.from_json("[]")


def test_pack_and_stack(houses):
    s = houses["two"]
    n = len(s.primitives)
    packed = S.pack_scene(s, max_primitives=n + 7)
    chex.assert_shape(packed.kind, (n + 7,))
    chex.assert_shape([packed.pos, packed.size], (n + 7, 3))
    assert (packed.kind[n:] == -1).all() and (packed.kind[:n] >= 0).all() and int(packed.num_primitives) == n
    for i in (0, n // 2, n - 1):
        p = s.primitives[i]
        assert packed.kind[i] == S.PRIMITIVE_KINDS.index(p.kind) and S.MATERIALS[packed.material[i]] == p.material
        np.testing.assert_allclose(packed.pos[i], p.pos, atol=1e-6)
        assert packed.object_id[i] == p.object_id
    assert (packed.object_id[:len(s.structure)] == S.STRUCTURE).all()
    chex.assert_shape(packed.room_rect, (S.MAX_ROOMS, 4))
    assert (packed.room_rect[len(s.rooms):] == 0).all()
    np.testing.assert_allclose(packed.room_rect[1], s.rooms[1].rect)
    group = [houses[0], houses[1], houses["eight"]]
    stacked = S.stack_scenes(group)
    budget = max(len(h.primitives) for h in group)
    chex.assert_shape(stacked.kind, (3, budget))
    chex.assert_shape(stacked.color, (3, budget, 3))
    assert stacked.num_primitives.tolist() == [len(h.primitives) for h in group]
    assert (stacked.kind[0, len(group[0].primitives):] == -1).all()
    with pytest.raises(ValueError, match="max_primitives"):
        S.pack_scene(s, max_primitives=n - 1)
