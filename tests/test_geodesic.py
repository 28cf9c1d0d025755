"""Occupancy grids and geodesic fields against straightforward references written here: a
per-cell loop with point-in-polygon and point-to-segment distances, and a heapq Dijkstra."""
import heapq
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import geodesic
from envs.scene import COLORS, STRUCTURE, Primitive, Room, Scene, SceneObject


def _box(pos, size, yaw=0.0, object_id=STRUCTURE):
    return Primitive("box", tuple(pos), yaw, tuple(size), COLORS["gray"], "wood", object_id)


def two_room_scene() -> Scene:
    """Two 3 x 2.5 m rooms side by side, a wall between them with a 1 m doorway under a lintel,
    a yawed sofa (two boxes) in room 0 and a round plant in room 1."""
    rooms = (
        Room(0, "living room", (0.0, 0.0, 3.0, 2.5), COLORS["beige"], "wood", COLORS["white"], "stone"),
        Room(1, "bedroom", (3.0, 0.0, 6.0, 2.5), COLORS["brown"], "wood", COLORS["white"], "stone"),
    )
    structure = (
        _box((3.0, 0.6, 1.3), (0.05, 0.6, 1.3)),      # wall y in [0, 1.2]
        _box((3.0, 2.35, 1.3), (0.05, 0.15, 1.3)),    # wall y in [2.2, 2.5]: doorway y in (1.2, 2.2)
        _box((3.0, 1.7, 2.4), (0.05, 0.5, 0.2)),      # lintel, bottom 2.2 m: never blocks
        _box((3.0, -0.05, 1.3), (3.0, 0.05, 1.3)),    # outer walls
        _box((3.0, 2.55, 1.3), (3.0, 0.05, 1.3)),
        _box((-0.05, 1.25, 1.3), (0.05, 1.25, 1.3)),
        _box((6.05, 1.25, 1.3), (0.05, 1.25, 1.3)),
    )
    yaw = 0.4
    c, s = math.cos(yaw), math.sin(yaw)
    sofa_at = np.array([1.4, 1.1])
    seat = _box((*sofa_at, 0.2), (0.6, 0.3, 0.2), yaw, 0)
    back_local = np.array([0.0, 0.35])  # the backrest sits behind the seat, in the sofa's frame
    back_xy = sofa_at + np.array([c * back_local[0] - s * back_local[1], s * back_local[0] + c * back_local[1]])
    back = _box((*back_xy, 0.45), (0.6, 0.05, 0.45), yaw, 0)
    sofa = SceneObject(0, "sofa", "beige", "leather", "large", (*sofa_at, 0.0), yaw,
                       ((0.6, 0.5, 0.0), (2.2, 1.8, 0.9)), 0, (seat, back))
    pot = Primitive("cylinder", (4.5, 0.8, 0.2), 0.0, (0.2, 0.2, 0.0), COLORS["green"], "ceramic", 1)
    lamp = Primitive("sphere", (4.5, 0.8, 2.0), 0.0, (0.1, 0.0, 0.0), COLORS["white"], "glass", 1)  # above the agent
    plant = SceneObject(1, "plant", "green", "ceramic", "small", (4.5, 0.8, 0.0), 0.0,
                        ((4.3, 0.6, 0.0), (4.7, 1.0, 2.1)), 1, (pot, lamp))
    return Scene(seed=7, split="test", rooms=rooms, structure=structure, objects=(sofa, plant))


# ----------------------------------------------------------------------------------------------
# References.


def _corners(box):
    cx, cy, hx, hy, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    return [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]


def _point_rect_distance_ref(p, box):
    """Polygon test with cross products, else the nearest of the four edge segments."""
    pts = _corners(box)
    edges = list(zip(pts, pts[1:] + pts[:1]))
    cross = [(bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) for (ax, ay), (bx, by) in edges]
    if all(c >= 0 for c in cross) or all(c <= 0 for c in cross):
        return 0.0
    best = math.inf
    for (ax, ay), (bx, by) in edges:
        t = ((p[0] - ax) * (bx - ax) + (p[1] - ay) * (by - ay)) / ((bx - ax) ** 2 + (by - ay) ** 2)
        t = min(1.0, max(0.0, t))
        best = min(best, math.hypot(p[0] - ax - t * (bx - ax), p[1] - ay - t * (by - ay)))
    return best


def _dijkstra_ref(free, cell, sources):
    """heapq Dijkstra on the 8-connected grid, diagonals only between two free side cells."""
    h, w = free.shape
    dist = np.full((h, w), np.inf)
    heap = []
    for s in sources:
        dist[s] = 0.0
        heap.append((0.0, s))
    heapq.heapify(heap)
    while heap:
        d, (y, x) = heapq.heappop(heap)
        if d > dist[y, x]:
            continue
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                ny, nx = y + dy, x + dx
                if (dy, dx) == (0, 0) or not (0 <= ny < h and 0 <= nx < w) or not free[ny, nx]:
                    continue
                if dy and dx and not (free[y, nx] and free[ny, x]):
                    continue
                nd = d + cell * (math.sqrt(2) if dy and dx else 1.0)
                if nd < dist[ny, nx]:
                    dist[ny, nx] = nd
                    heapq.heappush(heap, (nd, (ny, nx)))
    return dist


# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    return two_room_scene()


@pytest.fixture(scope="module")
def grid(scene):
    return geodesic.occupancy_grid(scene, cell=0.1)  # default inflate: radius + clearance


def test_object_footprint_is_the_tight_union_box(scene):
    sofa = geodesic.object_footprint(scene.objects[0])
    assert sofa[4] == pytest.approx(0.4)
    # The seat and backrest share the sofa's yaw: union in the local frame is
    # x in [-0.6, 0.6], y in [-0.3, 0.4].
    assert sofa[2:4] == pytest.approx([0.6, 0.35])
    local_mid = np.array([0.0, 0.05])
    c, s = math.cos(0.4), math.sin(0.4)
    assert sofa[:2] == pytest.approx(np.array([1.4, 1.1]) + [c * local_mid[0] - s * local_mid[1],
                                                             s * local_mid[0] + c * local_mid[1]])
    # The lamp above the agent does not count; the pot is a 0.2 m circle -> 0.2 m half square.
    plant = geodesic.object_footprint(scene.objects[1], agent_height=0.88)
    assert plant == pytest.approx([4.5, 0.8, 0.2, 0.2, 0.0])
    assert geodesic.object_footprint(scene.objects[1])[2] == pytest.approx(0.2)


def test_footprints_skip_primitives_above_the_agent(scene):
    boxes, owner = geodesic.footprint_boxes(scene, agent_height=0.88)
    assert len(boxes) == 6 + 2  # 6 walls (not the lintel) + sofa + plant
    assert sorted(owner.tolist()) == [-1] * 6 + [0, 1]
    assert not any(b[1] == pytest.approx(1.7) for b in boxes[owner == STRUCTURE])


def test_occupancy_matches_per_cell_loop(scene, grid):
    boxes, _ = geodesic.footprint_boxes(scene)
    h, w = grid.shape
    assert (h, w) == (25, 60)
    ref = np.zeros((h, w), bool)
    for iy in range(h):
        for ix in range(w):
            p = (grid.origin[0] + ix * 0.1, grid.origin[1] + iy * 0.1)
            in_room = any(r.rect[0] <= p[0] <= r.rect[2] and r.rect[1] <= p[1] <= r.rect[3] for r in scene.rooms)
            clear = all(_point_rect_distance_ref(p, b) >= 0.18 + 0.01 for b in boxes)
            ref[iy, ix] = in_room and clear
    np.testing.assert_array_equal(grid.free, ref)
    # The doorway is open (lintel ignored) and the sofa blocks its own centre.
    door = geodesic.world_to_cell_np(grid, (3.0, 1.7))
    sofa = geodesic.world_to_cell_np(grid, (1.4, 1.1))
    assert grid.free[door[0], door[1]] and not grid.free[sofa[0], sofa[1]]


@pytest.mark.parametrize("seed", [3, 17])
def test_occupancy_windows_match_the_dense_test_in_generated_houses(seed):
    """occupancy_grid tests each footprint only near itself; the dense test of every cell against
    every footprint (the module's own point-rectangle distance, no windows) must agree exactly."""
    from envs.scene import generate_house
    house = generate_house(seed)  # 3-6 rooms, 0.05 m cells
    grid = geodesic.occupancy_grid(house)
    boxes, _ = geodesic.footprint_boxes(house)
    pts = geodesic.cell_centers(grid.shape, grid.origin.astype(np.float64), grid.cell)
    rects = np.array([r.rect for r in house.rooms])
    in_room = ((pts[..., None, 0] >= rects[:, 0]) & (pts[..., None, 0] <= rects[:, 2])
               & (pts[..., None, 1] >= rects[:, 1]) & (pts[..., None, 1] <= rects[:, 3])).any(-1)
    clear = np.ones(grid.shape, bool)
    for b in boxes:
        clear &= geodesic.rect_distance(pts, b[None])[..., 0] >= 0.18 + 0.01
    np.testing.assert_array_equal(grid.free, in_room & clear)
    assert 0.2 < grid.free.mean() < 0.9


def test_origin_is_the_centre_of_cell_zero(grid):
    assert grid.origin == pytest.approx([0.05, 0.05])
    assert geodesic.cell_to_world(grid, np.array([2, 3])) == pytest.approx([0.35, 0.25])
    np.testing.assert_array_equal(geodesic.world_to_cell_np(grid, (0.35, 0.25)), [2, 3])


def test_distance_field_matches_reference_dijkstra(grid):
    goal = (5.2, 0.5)
    field = geodesic.distance_field(grid, goal)
    ref = _dijkstra_ref(np.asarray(grid.free), 0.1, [tuple(geodesic.world_to_cell_np(grid, goal))])
    np.testing.assert_array_equal(np.isinf(field), np.isinf(ref))
    np.testing.assert_allclose(field[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-6)
    assert np.isinf(field[~np.asarray(grid.free)]).all()
    # Going around the wall through the doorway is longer than the straight line.
    start = geodesic.world_to_cell_np(grid, (1.0, 0.4))
    assert field[start[0], start[1]] > math.dist((1.0, 0.4), goal) + 1.0


def test_random_grids_with_islands_match_reference():
    rng = np.random.default_rng(0)
    for trial in range(3):
        free = rng.random((14, 17)) > 0.3
        free[:, 8] = False  # a solid wall: the right half is unreachable from the left
        grid = geodesic.Grid(free=free, origin=np.zeros(2, np.float32), cell=0.05)
        left = np.argwhere(free[:, :8])
        sources = [tuple(c) for c in left[rng.choice(len(left), 3, replace=False)]]
        multi = geodesic.distance_field(grid, np.array(sources), goals_are_cells=True)
        np.testing.assert_allclose(multi, _dijkstra_ref(free, 0.05, sources), rtol=1e-6)
        assert np.isinf(multi[:, 9:]).all()
        singles = [geodesic.distance_field(grid, np.array(s), goals_are_cells=True) for s in sources]
        np.testing.assert_array_equal(multi, np.minimum.reduce(singles))


def test_geodesic_distance_and_bad_goals(grid):
    assert geodesic.geodesic_distance(grid, (1.0, 0.4), (1.0, 0.4)) == 0.0
    assert geodesic.geodesic_distance(grid, (1.4, 1.1), (5.2, 0.5)) == math.inf  # start in the sofa
    assert geodesic.geodesic_distance(grid, (-9.0, 0.0), (5.2, 0.5)) == math.inf
    assert geodesic.geodesic_distance(grid, (1.0, 0.4), (1.3, 0.4)) == pytest.approx(0.3, abs=1e-6)
    with pytest.raises(ValueError, match="blocked cell"):
        geodesic.distance_field(grid, (1.4, 1.1))
    with pytest.raises(ValueError, match="outside the grid"):
        geodesic.distance_field(grid, (10.0, 1.0))


def _margin_ref(field, cell, iy, ix, margin=2):
    """The field at (iy, ix) where finite, else, within `margin` cells (Chebyshev) of finite
    cells, the least field + octile distance over the nearest ring, else inf."""
    if np.isfinite(field[iy, ix]):
        return field[iy, ix]
    h, w = field.shape
    for ring in range(1, margin + 1):
        best = math.inf
        for qy in range(max(0, iy - ring), min(h, iy + ring + 1)):
            for qx in range(max(0, ix - ring), min(w, ix + ring + 1)):
                a, b = abs(qy - iy), abs(qx - ix)
                if np.isfinite(field[qy, qx]):
                    best = min(best, field[qy, qx] + cell * (max(a, b) - min(a, b) + math.sqrt(2) * min(a, b)))
        if best < math.inf:
            return best
    return math.inf


def _margin_field(field, cell):
    return np.array([[_margin_ref(field, cell, y, x) for x in range(field.shape[1])] for y in range(field.shape[0])])


def _extended_ref(ext, cell, iy, ix):
    """The values the device may give cell (iy, ix), by brute force, from ext = `_margin_field`:
    its margin value where it has one, else ext[c] + |(iy, ix) - c| over its nearest cells c
    with a margin value (Euclidean; every tie), else UNREACHABLE."""
    if np.isfinite(ext[iy, ix]):
        return [min(ext[iy, ix], geodesic.UNREACHABLE)]
    finite = np.argwhere(np.isfinite(ext))
    if not len(finite):
        return [geodesic.UNREACHABLE]
    d = np.hypot(*(finite - (iy, ix)).T) * cell
    return [ext[qy, qx] + d.min() for qy, qx in finite[d <= d.min() + 1e-9]]


def test_pockets_the_grid_cannot_enter_are_snapped_to_the_nearest_reachable_cell():
    """A free pocket walled off on the grid (a step that clips a corner can still land in one):
    its cells, and the walls' deeper cells, read the nearest reachable cell's value plus the
    straight distance to it (brute force, every tie allowed), never UNREACHABLE; reachable
    cells and the 2-cell margin keep their values; a field with no reachable cell stays
    UNREACHABLE."""
    cell = 0.05
    free = np.ones((20, 24), bool)
    free[4:13, 6:16] = False
    free[7:10, 9:13] = True  # the pocket: 3 x 4 free cells inside a 3-cell-thick wall
    field = geodesic.distance_field(geodesic.Grid(free=free, origin=np.zeros(2, np.float32), cell=cell),
                                    np.array([[17, 2]]), goals_are_cells=True)
    assert np.isinf(field[7:10, 9:13]).all()
    dev = geodesic.device_field(field, cell, np.float64)
    assert (dev < geodesic.UNREACHABLE).all()
    ext = _margin_field(field, cell)
    for iy, ix in np.argwhere(np.isinf(field)):
        assert min(abs(dev[iy, ix] - a) for a in _extended_ref(ext, cell, iy, ix)) < 1e-6, (iy, ix)
    np.testing.assert_array_equal(dev[np.isfinite(field)], field[np.isfinite(field)])
    assert (geodesic.device_field(np.full((2, 3, 4), np.inf), cell) == geodesic.UNREACHABLE).all()


def test_device_lookup_is_a_jittable_gather(scene, grid):
    field = geodesic.distance_field(grid, (5.2, 0.5))
    dev = geodesic.device_field(field, grid.cell, jnp.float16)
    assert np.isfinite(dev.astype(np.float32)).all()
    rng = np.random.default_rng(1)
    xy = rng.uniform([-0.5, -0.5], [6.5, 3.0], (8, 5, 2)).astype(np.float32)
    lookup = jax.jit(jax.vmap(geodesic.lookup, in_axes=(None, None, None, 0)), static_argnums=2)
    got = lookup(jnp.asarray(dev), jnp.asarray(grid.origin), grid.cell, jnp.asarray(xy))
    ext = _margin_field(field, grid.cell)
    chex.assert_shape(got, (8, 5))
    chex.assert_type(got, jnp.float32)
    for p, g in zip(xy.reshape(-1, 2), np.asarray(got).reshape(-1)):
        iy, ix = geodesic.world_to_cell_np(grid, p)
        inside = 0 <= iy < grid.shape[0] and 0 <= ix < grid.shape[1]
        allowed = _extended_ref(ext, grid.cell, iy, ix) if inside else [geodesic.UNREACHABLE]
        assert min(abs(g - a) / a for a in allowed) < 1e-3
    # Every collision-free pose reads a finite distance, even where its nearest cell is blocked.
    boxes, _ = geodesic.footprint_boxes(scene)
    pts = rng.uniform([0.0, 0.0], [6.0, 2.5], (4000, 2))
    ok = geodesic.rect_distance(pts, boxes).min(-1) >= 0.18
    cells = geodesic.world_to_cell_np(grid, pts[ok])
    assert (~np.asarray(grid.free)[cells[:, 0], cells[:, 1]]).any()
    d = np.asarray(lookup(jnp.asarray(dev), jnp.asarray(grid.origin), grid.cell, jnp.asarray(pts[ok], jnp.float32)))
    assert (d < geodesic.UNREACHABLE).all()
