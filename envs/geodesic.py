"""Occupancy grids and geodesic distance fields of a house.

Footprints: what the agent can bump into, seen from above. Every primitive whose bottom is below
the agent's height blocks (a lintel over a doorway or a wall-mounted screen above the agent does
not). Each structure primitive is its own yawed rectangle; each object's blocking primitives are
merged into one yawed rectangle in the object's frame (the union box of their xy extents, rotated
by the object's yaw). Cylinders, spheres and capsules count as their bounding squares.

Grid convention: `free[iy, ix]` is cell (iy, ix), whose CENTRE is at
`origin + (ix * cell, iy * cell)` (x, y world metres): rows go along +y, columns along +x.
A cell is free when its centre lies in some room rectangle and the agent's disc of radius
`inflate` centred there overlaps no footprint (it may touch: distance >= radius).

Geodesics are shortest paths on the 8-connected graph of free cells (edge lengths cell and
cell * sqrt(2); a diagonal step needs both side cells free, so paths never cut a corner), solved
by `scipy.sparse.csgraph.dijkstra` on the host. Host fields keep +inf where unreachable; device
fields (`device_field`) hold the finite sentinel UNREACHABLE instead, so no inf/NaN reaches a
metric; `lookup` gathers them inside jit.
"""
from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax.numpy as jnp
import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph

from envs.config import GRID_CELL, AgentConfig
from envs.scene import Primitive, Scene, SceneObject, primitive_bounds

# Device value for "no path" (m); exactly representable in float16. Test reachability with
# `field < UNREACHABLE`.
UNREACHABLE = 1024.0

_ROUND_KINDS = ("cylinder", "sphere", "capsule")


@flax.struct.dataclass
class Grid:
    """Occupancy of one house. free: (H, W) bool; origin: (2,) float32 world (x, y) of the centre
    of cell (0, 0); cell: edge length (m)."""

    free: Any
    origin: Any
    cell: float = flax.struct.field(pytree_node=False, default=GRID_CELL)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.free.shape)


# ----------------------------------------------------------------------------------------------
# Footprints.


def _half_extent(p: Primitive) -> tuple[float, float]:
    """xy half extents of a primitive in its own yawed frame (round kinds: radius, radius)."""
    return (p.size[0], p.size[1]) if p.kind == "box" else (p.size[0], p.size[0])


def blocks(p: Primitive, agent_height: float) -> bool:
    """True when the primitive reaches below the top of the agent (so the agent can hit it)."""
    return primitive_bounds(p)[0][2] < agent_height


def object_footprint(obj: SceneObject, agent_height: float | None = None) -> np.ndarray | None:
    """Yawed footprint rectangle of an object: (5,) [cx, cy, hx, hy, yaw] in world metres/radians.

    The union box, in the object's frame (origin obj.position, rotated by obj.yaw), of the xy
    extents of its primitives; only primitives with bottom below `agent_height` count when it is
    given. None when no primitive counts.
    """
    prims = [p for p in obj.primitives if agent_height is None or blocks(p, agent_height)]
    if not prims:
        return None
    c, s = np.cos(obj.yaw), np.sin(obj.yaw)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for p in prims:
        d = np.array(p.pos[:2]) - np.array(obj.position[:2])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        hx, hy = _half_extent(p)
        dq = p.yaw - obj.yaw if p.kind == "box" else 0.0
        ext = np.array([abs(np.cos(dq)) * hx + abs(np.sin(dq)) * hy, abs(np.sin(dq)) * hx + abs(np.cos(dq)) * hy])
        lo, hi = np.minimum(lo, local - ext), np.maximum(hi, local + ext)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    centre = np.array(obj.position[:2]) + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    return np.array([centre[0], centre[1], half[0], half[1], obj.yaw], np.float64)


def footprint_boxes(scene: Scene, agent_height: float = AgentConfig.height) -> tuple[np.ndarray, np.ndarray]:
    """All collision footprints of a scene as yawed rectangles.

    Returns boxes (N, 5) [cx, cy, hx, hy, yaw] (m, rad) and owner (N,) int: the object_id of an
    object's footprint, or STRUCTURE (-1) for a structure primitive.
    """
    rows, owner = [], []
    for p in scene.structure:
        if blocks(p, agent_height):
            hx, hy = _half_extent(p)
            rows.append([p.pos[0], p.pos[1], hx, hy, p.yaw if p.kind == "box" else 0.0])
            owner.append(p.object_id)
    for obj in scene.objects:
        box = object_footprint(obj, agent_height)
        if box is not None:
            rows.append(box)
            owner.append(obj.object_id)
    return np.array(rows, np.float64).reshape(-1, 5), np.array(owner, np.int64)


def rect_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from points (..., 2) to yawed rectangles (N, 5): (..., N); 0 inside."""
    d = points[..., None, :] - boxes[:, :2]
    c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    outside = np.maximum(np.abs(local) - boxes[:, 2:4], 0.0)
    return np.sqrt((outside ** 2).sum(-1))


# ----------------------------------------------------------------------------------------------
# Occupancy grid.


def cell_centers(grid_shape: tuple[int, int], origin, cell: float) -> np.ndarray:
    """World (x, y) of every cell centre: (H, W, 2)."""
    h, w = grid_shape
    iy, ix = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.stack([origin[0] + ix * cell, origin[1] + iy * cell], -1)


def occupancy_grid(scene: Scene, cell: float = GRID_CELL, inflate: float = AgentConfig.radius + AgentConfig.clearance,
                   agent_height: float = AgentConfig.height) -> Grid:
    """Rasterise the navigable floor of `scene` (see module docstring); the grid covers
    `scene.bounds` with cells of `cell` metres. Each footprint is tested only on the cells within
    its reach (half-diagonal + inflate + one cell)."""
    if not scene.rooms:
        raise ValueError(f"scene {scene.seed}: no rooms, nothing is navigable")
    if cell <= 0 or inflate < 0:
        raise ValueError(f"occupancy_grid: cell = {cell} must be > 0 and inflate = {inflate} >= 0")
    x0, y0, x1, y1 = scene.bounds
    shape = (max(1, int(np.ceil((y1 - y0) / cell - 1e-9))), max(1, int(np.ceil((x1 - x0) / cell - 1e-9))))
    origin = np.array([x0 + cell / 2, y0 + cell / 2])
    pts = cell_centers(shape, origin, cell)
    rects = np.array([r.rect for r in scene.rooms], np.float64)
    free = ((pts[..., None, 0] >= rects[:, 0]) & (pts[..., None, 0] <= rects[:, 2])
            & (pts[..., None, 1] >= rects[:, 1]) & (pts[..., None, 1] <= rects[:, 3])).any(-1)
    boxes, _ = footprint_boxes(scene, agent_height)
    for box in boxes:  # only the cells within reach of each footprint can be blocked by it
        reach = np.hypot(box[2], box[3]) + inflate + cell
        (i0, j0), (i1, j1) = (np.clip(world_to_cell_np(Grid(free, origin, cell), box[:2] + sign * reach)
                                      + (sign > 0), 0, shape) for sign in (-1, 1))
        window = pts[i0:i1, j0:j1]
        free[i0:i1, j0:j1] &= rect_distance(window, box[None])[..., 0] >= inflate
    return Grid(free=free, origin=origin.astype(np.float32), cell=float(cell))


# ----------------------------------------------------------------------------------------------
# Geodesic distances (host).


def world_to_cell_np(grid: Grid, xy) -> np.ndarray:
    """Nearest cell (iy, ix) of world points (..., 2) -> (..., 2) int, not clipped."""
    xy = np.asarray(xy, np.float64)
    ij = np.rint((xy - np.asarray(grid.origin, np.float64)) / grid.cell).astype(np.int64)
    return ij[..., ::-1]


def cell_to_world(grid: Grid, cells) -> np.ndarray:
    """Centre (x, y) of cells (..., 2) given as (iy, ix) -> (..., 2) float32."""
    cells = np.asarray(cells)
    return (np.asarray(grid.origin) + cells[..., ::-1] * grid.cell).astype(np.float32)


def grid_graph(free: np.ndarray, cell: float) -> scipy.sparse.csr_matrix:
    """Undirected 8-connected graph over all H*W cells (node = iy * W + ix); edges join free
    cells only, diagonals only where both side cells are free."""
    h, w = free.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, weights = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, h - dy), slice(max(0, -dx), w - max(0, dx)))
        b = (slice(dy, h), slice(max(0, dx), w - max(0, -dx)))
        ok = free[a] & free[b]
        if dy and dx:
            ok &= free[a[0], b[1]] & free[b[0], a[1]]  # the two side cells
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        weights.append(np.full(ok.sum(), cell * (np.sqrt(2.0) if dy and dx else 1.0)))
    n = h * w
    return scipy.sparse.csr_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _source_nodes(grid: Grid, goals, goals_are_cells: bool) -> np.ndarray:
    goals = np.asarray(goals).reshape(-1, 2)
    cells = goals.astype(np.int64) if goals_are_cells else world_to_cell_np(grid, goals)
    h, w = grid.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)
    if not inside.all():
        raise ValueError(f"distance_field: goal {goals[~inside][0].tolist()} lies outside the grid {grid.shape}")
    blocked = ~np.asarray(grid.free)[cells[:, 0], cells[:, 1]]
    if blocked.any():
        raise ValueError(f"distance_field: goal {goals[blocked][0].tolist()} is in a blocked cell")
    return cells[:, 0] * w + cells[:, 1]


def distance_field(grid: Grid, goals, goals_are_cells: bool = False,
                   graph: scipy.sparse.csr_matrix | None = None) -> np.ndarray:
    """Geodesic distance (m) from every cell to the nearest of several goals: (H, W) float32,
    +inf where unreachable or blocked.

    goals: world points (K, 2) or (2,), or cells (K, 2) as (iy, ix) with goals_are_cells; each
    must fall in a free cell. graph: `grid_graph(grid.free, grid.cell)`, to reuse across calls.
    """
    graph = grid_graph(np.asarray(grid.free), grid.cell) if graph is None else graph
    sources = _source_nodes(grid, goals, goals_are_cells)
    dist = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=sources, min_only=True)
    return dist.reshape(grid.shape).astype(np.float32)


def geodesic_distance(grid: Grid, a_xy, b_xy) -> float:
    """Geodesic distance (m) between two world points; +inf when a is blocked or cut off from b."""
    ia = world_to_cell_np(grid, a_xy)
    h, w = grid.shape
    if not (0 <= ia[0] < h and 0 <= ia[1] < w):
        return float("inf")
    return float(distance_field(grid, b_xy)[ia[0], ia[1]])


def device_field(field: np.ndarray, cell: float, dtype=jnp.float32, margin: int = 2) -> np.ndarray:
    """Host field(s) (..., H, W) (inf = unreachable) on a grid of `cell` m -> finite array for
    the device.

    A collision-free agent can stand where its NEAREST cell centre is blocked (up to half a
    diagonal, 0.035 m at 0.05 m cells, from the position that was tested), so the reachable
    values are extended `margin` cells into blocked cells: each such cell takes the smallest
    neighbour value plus the step length (the path first steps back onto free floor).
    Every cell still without a value (a pocket the 8-connected grid cannot enter, which a step
    that clips a corner between two footprints can; or the inside of furniture) is snapped, as
    habitat snaps a position to its navmesh: it takes the value of the nearest cell with one
    (Euclidean, `snap_to_reachable`) plus the straight distance to it. So every position in the
    grid reads a finite distance, and a reward never pays d_{t-1} - UNREACHABLE. Only fields
    with no reachable cell at all stay UNREACHABLE (and points outside the grid, `lookup`).
    """
    out = np.asarray(field, np.float64)
    steps = [(dy, dx, cell * math.hypot(dy, dx)) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    h, w = out.shape[-2:]
    for _ in range(margin):
        padded = np.pad(out, [(0, 0)] * (out.ndim - 2) + [(1, 1), (1, 1)], constant_values=np.inf)
        best = np.full_like(out, np.inf)
        for dy, dx, length in steps:
            best = np.minimum(best, padded[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w] + length)
        out = np.where(np.isfinite(out), out, best)
    out = snap_to_reachable(out, cell)
    return np.where(np.isfinite(out), np.minimum(out, UNREACHABLE), UNREACHABLE).astype(dtype)


def snap_to_reachable(field: np.ndarray, cell: float) -> np.ndarray:
    """Field(s) (..., H, W) float64 with each +inf cell replaced by field[c] + |cell - c| (m), c its
    nearest finite cell (Euclidean; `scipy.ndimage.distance_transform_edt`); slices with no
    finite cell are left as they are. Slices that share a finite mask (one house's goals) share
    one transform."""
    flat = field.reshape((-1,) + field.shape[-2:]).copy()
    transforms = {}
    for i, f in enumerate(flat):
        reach = np.isfinite(f)
        if reach.all() or not reach.any():
            continue
        key = np.packbits(reach).tobytes()
        if key not in transforms:
            transforms[key] = scipy.ndimage.distance_transform_edt(~reach, sampling=cell, return_indices=True)
        dist, (iy, ix) = transforms[key]
        flat[i] = np.where(reach, f, f[iy, ix] + dist)
    return flat.reshape(field.shape)


# ----------------------------------------------------------------------------------------------
# Device side (jittable).


def world_to_cell(origin, cell: float, xy):
    """Nearest cell (iy, ix) int32 (..., 2) of world points xy (..., 2); not clipped."""
    ij = jnp.round((xy - origin) / cell).astype(jnp.int32)
    return ij[..., ::-1]


def lookup(field, origin, cell: float, xy):
    """Distance (m) of world points xy (..., 2) from a device field (H, W): value of the nearest
    cell, float32 (...). Points outside the grid read UNREACHABLE. Nearest-cell (not bilinear)
    so a value never mixes a free cell with a blocked neighbour's sentinel."""
    h, w = field.shape
    ij = world_to_cell(origin, cell, xy)
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < h) & (ij[..., 1] >= 0) & (ij[..., 1] < w)
    value = field[jnp.clip(ij[..., 0], 0, h - 1), jnp.clip(ij[..., 1], 0, w - 1)].astype(jnp.float32)
    return jnp.where(inside, value, UNREACHABLE)
