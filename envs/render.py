"""Batched RGB-D ray caster over analytic primitives (boxes, vertical cylinders, spheres, vertical
capsules) plus the floor and ceiling planes, in pure JAX.

Camera model (DESIGN.md): pixel (r, c), row 0 at the top, casts the ray p(t) = o + t * d with
    d = forward + u * right + v * up,  u = (2 (c + 0.5) / W - 1) tan(hfov / 2),
                                       v = (1 - 2 (r + 0.5) / H) tan(hfov / 2) H / W,
forward = (cos(pitch) cos(yaw), cos(pitch) sin(yaw), sin(pitch)), right = (sin(yaw), -cos(yaw), 0),
up = right x forward (world up at pitch 0; DESIGN.md's `forward x right` would point down).
Because d has forward component 1, the ray parameter t of a hit IS its z-depth (distance along
the optical axis); the Euclidean ray length is t * |d|.

Hit rule: a pixel sees the nearest surface crossing with 1e-4 m < t <= max_depth (t = z-depth).
Every primitive is convex, so a ray meets it in one interval [t_in, t_out]; the crossing is t_in,
or t_out when the camera is inside (t_in <= 0 < t_out), as `mujoco.mj_ray` does. Nothing within
max_depth is a miss: depth = max_depth, primitive id -1, rgb = BACKGROUND. Floor (z = 0) and
ceiling (z = ceiling_height) are seen from between them; their primitive id is -1 too.

Two passes per frame: (1) depth pass: the nearest hit's primitive per ray, as one integer min
over hit keys (float bits of t with the primitive index in the low bits; `_hit_key`), whose
float part is the depth (within a relative 2^(index bits - 23), `_decode_key`); (2) shading, once
per pixel: the winner's parameters, normal, procedural material texture, Lambert + ambient +
headlight lighting.
The depth pass has three strategies, all giving the same keys (tests check they agree):
  "brute"  every ray against every primitive, one fused min over P;
  "scan"   the same in chunks of `chunk` primitives with a running minimum (bounded memory);
  "cull"   (default) each image is cut into tiles; a primitive survives a tile if its oriented
           bounding box meets the tile's frustum and is not behind the tile's occluder (one box
           face, the floor or the ceiling that all four corner rays of the tile meet); the
           survivors of all tiles of the batch are cut into chunks of k and processed as one
           balanced work list (`_nearest_worklist`), so the cost follows the batch's total
           number of survivors. A batch whose work list would exceed `budget` chunks per tile
           on average falls back to "brute".
"""
from __future__ import annotations

import argparse
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.files import write_text
from envs.timing import timed
from envs.scene import BOX, CYLINDER, MATERIALS, PackedScene, Scene, pack_scene

T_MIN = 1e-4                                   # m; crossings nearer than this are ignored
CEILING_COLOR = (0.93, 0.92, 0.88)
OUTSIDE_FLOOR_COLOR = (0.55, 0.55, 0.55)       # floor outside every room rectangle
BACKGROUND = (0.70, 0.78, 0.86)                # rgb of a miss (nothing within max_depth)
SKY = (0.80, 0.88, 0.96)                       # what glass reflects
LIGHT_DIR = (0.35, 0.25, 0.90)                 # towards the light, normalised in code
AMBIENT, DIFFUSE, HEADLIGHT = 0.40, 0.45, 0.20
METHODS = ("brute", "scan", "cull")
WOOD, METAL, FABRIC, LEATHER, PLASTIC, CERAMIC, GLASS, STONE = range(8)
assert MATERIALS == ("wood", "metal", "fabric", "leather", "plastic", "ceramic", "glass", "stone")


# ----------------------------------------------------------------------------------------------
# Camera.

def camera_basis(yaw, pitch):
    """Orthonormal (forward, right, up), each (..., 3), for yaw/pitch (...) in radians."""
    cy, sy, cp, sp = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch)
    forward = jnp.stack([cp * cy, cp * sy, sp], -1)
    right = jnp.stack([sy, -cy, jnp.zeros_like(cy)], -1)
    up = jnp.cross(right, forward)
    return forward, right, up


def pixel_uv(height: int, width: int, hfov_deg: float):
    """Image-plane offsets u (W,) and v (H,) of pixel centres (module docstring)."""
    tx = math.tan(math.radians(hfov_deg) / 2)
    u = (2 * (np.arange(width) + 0.5) / width - 1) * tx
    v = (1 - 2 * (np.arange(height) + 0.5) / height) * tx * height / width
    return jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32)


def pixel_rays(yaw, pitch, *, height: int, width: int, hfov_deg: float):
    """Unnormalised ray directions d (H, W, 3) of one camera; forward component of each is 1."""
    f, r, up = camera_basis(yaw, pitch)
    u, v = pixel_uv(height, width, hfov_deg)
    return f + u[None, :, None] * r + v[:, None, None] * up


# ----------------------------------------------------------------------------------------------
# Depth pass.

def _prim_frame(packed: PackedScene, origin):
    """Per-primitive quantities shared by all rays of one camera at `origin` (3,).

    Returns a dict of (P,) arrays: kind, cos/sin of yaw, the camera origin in the primitive's frame
    (ox, oy, oz), box half-extents hx, hy, the z half-extent ez (box hz, else half_height) and the
    radius r (cylinder, sphere, capsule). A sphere is a capsule with half_height 0.
    """
    rel = origin - packed.pos
    cs, sn = jnp.cos(packed.yaw), jnp.sin(packed.yaw)
    box = packed.kind == BOX
    return dict(
        kind=packed.kind, cs=cs, sn=sn,
        ox=cs * rel[:, 0] + sn * rel[:, 1], oy=-sn * rel[:, 0] + cs * rel[:, 1], oz=rel[:, 2],
        hx=packed.size[:, 0], hy=packed.size[:, 1],
        ez=jnp.where(box, packed.size[:, 2], packed.size[:, 1]), r=packed.size[:, 0],
    )


def _safe_inv(x):
    return 1.0 / jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _local_xy(pf: dict, dx, dy):
    """World ray directions (x, y) turned into the primitives' yawed frames."""
    return pf["cs"] * dx + pf["sn"] * dy, -pf["sn"] * dx + pf["cs"] * dy


def _slabs(pf: dict, lx, ly, dz):
    """Entry crossings lo (x, y, z) of the slabs |x| <= hx, |y| <= hy, |z| <= ez in local frames,
    the box interval (t_in, t_out) they bound, and the z slab (lo_z, hi_z) alone."""
    def slab(o, e, direction):
        inv = _safe_inv(direction)
        t1, t2 = (-e - o) * inv, (e - o) * inv
        return jnp.minimum(t1, t2), jnp.maximum(t1, t2)

    (lo_x, hi_x), (lo_y, hi_y), (lo_z, hi_z) = (
        slab(pf["ox"], pf["hx"], lx), slab(pf["oy"], pf["hy"], ly), slab(pf["oz"], pf["ez"], dz))
    t_in = jnp.maximum(jnp.maximum(lo_x, lo_y), lo_z)
    t_out = jnp.minimum(jnp.minimum(hi_x, hi_y), hi_z)
    return (lo_x, lo_y, lo_z), (t_in, t_out), (lo_z, hi_z)


def _box_entry(pf: dict, dx, dy, dz):
    """Entry t (inf: a miss, the camera inside, or not a box) and entry face id (axis * 2 + [the
    ray runs towards +axis]) of rays against the boxes of `pf`."""
    lx, ly = _local_xy(pf, dx, dy)
    (lo_x, lo_y, lo_z), (t_in, t_out), _ = _slabs(pf, lx, ly, dz)
    axis = jnp.where(lo_x >= jnp.maximum(lo_y, lo_z), 0, jnp.where(lo_y >= lo_z, 1, 2))
    towards = jnp.where(axis == 0, lx > 0, jnp.where(axis == 1, ly > 0, dz > 0))
    ok = (pf["kind"] == BOX) & (t_in <= t_out) & (t_in > T_MIN)
    return jnp.where(ok, t_in, jnp.inf), axis * 2 + towards


def _ray_prim_t(pf: dict, dx, dy, dz, max_depth):
    """Hit parameter t of rays (world directions dx, dy, dz) against primitives `pf` (from
    `_prim_frame`, arrays broadcast against the rays); +inf where there is no hit in
    (T_MIN, max_depth]. Slab test for boxes; for round kinds the infinite vertical cylinder
    x^2 + y^2 = r^2 clipped by the z slab, united with the end spheres at z = +-half_height for
    capsules and spheres (intervals: empty = (inf, -inf), intersection = (max, min), union = (min, max)).
    """
    inf = jnp.float32(jnp.inf)
    ox, oy, oz = pf["ox"], pf["oy"], pf["oz"]
    lx, ly = _local_xy(pf, dx, dy)
    _, (box_in, box_out), (lo_z, hi_z) = _slabs(pf, lx, ly, dz)

    # Rotation-invariant xy quantities of the round kinds (a, A are per ray only).
    r = pf["r"]
    a = dx * dx + dy * dy
    b = ox * lx + oy * ly
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / jnp.maximum(a, 1e-20)
    vertical = a < 1e-12
    side_in = jnp.where(vertical, jnp.where(c <= 0, -inf, inf), jnp.where(disc >= 0, (-b - sq) * inv_a, inf))
    side_out = jnp.where(vertical, jnp.where(c <= 0, inf, -inf), jnp.where(disc >= 0, (-b + sq) * inv_a, -inf))
    cyl_in, cyl_out = jnp.maximum(side_in, lo_z), jnp.minimum(side_out, hi_z)

    inv_aa = 1.0 / (a + dz * dz)
    cap_in = jnp.where(cyl_in <= cyl_out, cyl_in, inf)
    cap_out = jnp.where(cyl_in <= cyl_out, cyl_out, -inf)
    for z0 in (pf["ez"], -pf["ez"]):
        w = oz - z0
        bb = b + w * dz
        dd = bb * bb - (c + w * w) / inv_aa
        s = jnp.sqrt(jnp.maximum(dd, 0.0))
        cap_in = jnp.minimum(cap_in, jnp.where(dd >= 0, (-bb - s) * inv_aa, inf))
        cap_out = jnp.maximum(cap_out, jnp.where(dd >= 0, (-bb + s) * inv_aa, -inf))

    kind = pf["kind"]
    t_in = jnp.where(kind == BOX, box_in, jnp.where(kind == CYLINDER, cyl_in, cap_in))
    t_out = jnp.where(kind == BOX, box_out, jnp.where(kind == CYLINDER, cyl_out, cap_out))
    t = jnp.where(t_in > T_MIN, t_in, t_out)
    hit = (kind >= 0) & (t_in <= t_out) & (t > T_MIN) & (t <= max_depth)
    return jnp.where(hit, t, inf)


def _hit_key(t, index, bits: int):
    """int32 key of hits t >= 0 (inf = none) at primitive `index`: the float bits of t, which order
    like t as integers, with the low `bits` mantissa bits replaced by the index. One integer min
    then gives the nearest hit and its primitive together (ties within a relative 2^(bits - 23)
    go to the lower index); `_decode_key` splits it again."""
    return (jax.lax.bitcast_convert_type(t, jnp.int32) & ~((1 << bits) - 1)) | index


def _key_bits(p: int) -> int:
    return max(int(p).bit_length(), 1)            # indices 0..p (p = the culling's "none")


def _nearest_brute(pf, d, max_depth):
    """Nearest-hit key (N,) of rays d (N, 3) against all P primitives."""
    p = pf["kind"].shape[0]
    t = _ray_prim_t(jax.tree.map(lambda x: x[None, :], pf), d[:, 0:1], d[:, 1:2], d[:, 2:3], max_depth)
    return _hit_key(t, jnp.arange(p, dtype=jnp.int32), _key_bits(p)).min(-1)


def _nearest_scan(pf, d, max_depth, chunk: int):
    """As `_nearest_brute`, over chunks of `chunk` primitives with a running minimum."""
    p = pf["kind"].shape[0]
    n_chunks = -(-p // chunk)
    pad = n_chunks * chunk - p
    padded = {k: jnp.pad(v, (0, pad), constant_values=-1 if k == "kind" else 0) for k, v in pf.items()}
    chunks = jax.tree.map(lambda x: x.reshape(n_chunks, 1, chunk), padded)
    index = jnp.arange(n_chunks * chunk, dtype=jnp.int32).reshape(n_chunks, 1, chunk)
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]

    def body(best, xs):
        pc, ic = xs
        key = _hit_key(_ray_prim_t(pc, dx, dy, dz, max_depth), ic, _key_bits(p)).min(-1)
        return jnp.minimum(best, key), None

    init = jnp.full((d.shape[0],), jnp.iinfo(jnp.int32).max, jnp.int32)
    return jax.lax.scan(body, init, (chunks, index))[0]


def _decode_key(key, p: int):
    """Primitive index (...,) and hit t (...,) (inf = none) from nearest-hit keys over p primitives.
    t is the key's float with its low index bits cleared: at most a relative 2^(bits - 23) short
    of the exact hit (6e-5 for P < 512: under 0.6 mm at 10 m). Re-intersecting the winner for
    the exact t cost 3x the whole RGB-D render on CPU, as XLA copies that arithmetic into every
    shading fusion."""
    mask = (1 << _key_bits(p)) - 1
    t = jax.lax.bitcast_convert_type(key & ~mask, jnp.float32)
    found = t < jnp.inf
    return jnp.where(found, key & mask, 0), jnp.where(found, t, jnp.inf)


def _tile_shape(height: int, width: int, tile: int) -> tuple[int, int]:
    return math.gcd(height, tile), math.gcd(width, tile)


def _tile_survivors(packed: PackedScene, pf: dict, origin, yaw, pitch, *, height, width, hfov_deg, max_depth,
                     tile):
    """Frustum and occlusion cull of one camera: mask (T, P) of the primitives that may be seen
    in each image tile (th x tw pixels, tiles row-major). A primitive survives a tile if its
    oriented bounding box is not entirely outside one of the tile's four side planes, and its
    nearest z-depth is not beyond the tile's occlusion depth: max_depth, or, if the tile's four
    corner rays all enter the same face of one box (or all meet the floor, or all the ceiling),
    the farthest of those four hits; every ray of the tile crosses that convex face within the
    corners' hull, so nothing farther is visible."""
    th, tw = _tile_shape(height, width, tile)
    f, r, up = camera_basis(yaw, pitch)
    tx = math.tan(math.radians(hfov_deg) / 2)
    ty = tx * height / width
    u_edges = jnp.asarray((2 * np.arange(0, width + 1, tw) / width - 1) * tx, jnp.float32)
    v_edges = jnp.asarray((1 - 2 * np.arange(0, height + 1, th) / height) * ty, jnp.float32)
    # Inward side-plane normals through the camera centre: x_r >= u0 x_f, x_r <= u1 x_f, ...
    n_left = r[None] - u_edges[:-1, None] * f[None]      # (Wt, 3)
    n_right = u_edges[1:, None] * f[None] - r[None]
    n_bottom = up[None] - v_edges[1:, None] * f[None]    # (Ht, 3)
    n_top = v_edges[:-1, None] * f[None] - up[None]

    cs, sn = jnp.cos(packed.yaw), jnp.sin(packed.yaw)
    kind, size = packed.kind, packed.size
    round_r = size[:, 0]
    ext = jnp.where((kind == BOX)[:, None], size, jnp.stack([
        round_r, round_r, size[:, 1] + jnp.where(kind == CYLINDER, 0.0, round_r)], -1))
    rel = packed.pos - origin                            # (P, 3)

    def support(n):                                      # max over the OBB of n . (x - origin): (..., P)
        na1 = n[..., 0:1] * cs + n[..., 1:2] * sn
        na2 = -n[..., 0:1] * sn + n[..., 1:2] * cs
        return (n[..., None, :] * rel).sum(-1) + jnp.abs(na1) * ext[:, 0] + jnp.abs(na2) * ext[:, 1] \
            + jnp.abs(n[..., 2:3]) * ext[:, 2]

    margin = 1e-3
    col_ok = (support(n_left) >= -margin) & (support(n_right) >= -margin)     # (Wt, P)
    row_ok = (support(n_bottom) >= -margin) & (support(n_top) >= -margin)     # (Ht, P)
    near_f = -support(-f)                                                     # min f . (x - o), (P,)

    d_corner = f + u_edges[None, :, None] * r + v_edges[:, None, None] * up    # (Ht + 1, Wt + 1, 3)
    t_box, face = _box_entry(jax.tree.map(lambda x: x[None, None], pf), d_corner[..., 0:1],
                             d_corner[..., 1:2], d_corner[..., 2:3])           # (Ht + 1, Wt + 1, P)

    def corners(x):                                                           # (4, Ht, Wt, ...)
        return jnp.stack([x[:-1, :-1], x[:-1, 1:], x[1:, :-1], x[1:, 1:]])

    same_face = (corners(face) == face[None, :-1, :-1]).all(0)
    z_box = jnp.where(same_face, corners(t_box).max(0), jnp.inf).min(-1)      # (Ht, Wt)
    t_floor, t_ceil = _planes(origin, d_corner, packed.ceiling_height, max_depth)
    z_occ = jnp.minimum(jnp.minimum(z_box, corners(t_floor).max(0)), corners(t_ceil).max(0))
    z_occ = jnp.minimum(z_occ, max_depth).reshape(-1)                         # (T,)
    ok = (kind >= 0)[None] & (near_f[None] <= z_occ[:, None] * (1 + 1e-5) + margin)
    return (row_ok[:, None, :] & col_ok[None, :, :]).reshape(-1, kind.shape[0]) & ok


def _tiled(x, th: int, tw: int):
    """(H, W, ...) -> (T, th * tw, ...), tiles row-major."""
    h, w = x.shape[:2]
    x = x.reshape(h // th, th, w // tw, tw, *x.shape[2:])
    x = jnp.swapaxes(x, 1, 2)
    return x.reshape((h // th) * (w // tw), th * tw, *x.shape[4:])


def _untiled(x, height: int, width: int, th: int, tw: int):
    """Inverse of `_tiled`: (T, th * tw, ...) -> (H, W, ...)."""
    x = x.reshape(height // th, width // tw, th, tw, *x.shape[2:])
    return jnp.swapaxes(x, 1, 2).reshape(height, width, *x.shape[4:])


def _nearest_worklist(pf, yaw, pitch, mask, *, height, width, hfov_deg, max_depth, th, tw, k, budget):
    """Nearest-hit keys (B, H, W) of the B cameras (yaw, pitch (B,)) against each tile's survivors
    `mask` (B, T, P), and whether the work budget overflowed (then the keys are incomplete).

    Work is balanced over the whole batch: each tile's survivors are cut into chunks of k, all
    chunks of all tiles form one list of static length W = budget * B * T, and a chunk tests its
    tile's th * tw rays (made on the fly from the camera basis) against its k primitives; keys
    meet in their pixels by a scatter-min. Cost ~ the batch's total number of survivors.
    """
    b, t, p = mask.shape
    n_work = max(int(budget * b * t), 1)
    count = mask.sum(-1).reshape(-1).astype(jnp.int32)                       # (B*T,)
    chunks = (count + k - 1) // k
    chunk_end = jnp.cumsum(chunks)
    chunk_start, cand_start = chunk_end - chunks, jnp.cumsum(count) - count
    tile_ids = jnp.arange(b * t, dtype=jnp.int32)
    tile_of = jax.lax.cummax(jnp.zeros((n_work,), jnp.int32).at[chunk_start].max(tile_ids, mode="drop"))
    rank = (jnp.arange(n_work, dtype=jnp.int32) - chunk_start[tile_of])[:, None] * k + jnp.arange(k)
    valid = rank < count[tile_of][:, None]                                   # (W, k)
    # All tiles' survivors in one list, tile after tile (tile i's from cand_start[i] on).
    n_list = n_work * k
    slot = jnp.where(mask, cand_start.reshape(b, t, 1) + jnp.cumsum(mask, -1, dtype=jnp.int32) - 1, n_list)
    survivors = jnp.zeros((n_list,), jnp.int32).at[slot.reshape(-1)].set(
        jnp.broadcast_to(jnp.arange(p, dtype=jnp.int32), mask.shape).reshape(-1), mode="drop")
    prim = survivors[jnp.minimum(cand_start[tile_of][:, None] + rank, n_list - 1)]
    cam = tile_of // t
    pc = jax.tree.map(lambda x: x[cam[:, None], prim][:, None, :], pf)       # (W, 1, k)
    pc["kind"] = jnp.where(valid[:, None, :], pc["kind"], -1)

    u, v = pixel_uv(height, width, hfov_deg)
    u_tile = _tiled(jnp.broadcast_to(u[None, :], (height, width)), th, tw)   # (T, n)
    v_tile = _tiled(jnp.broadcast_to(v[:, None], (height, width)), th, tw)
    uw, vw = u_tile[tile_of % t], v_tile[tile_of % t]                        # (W, n)
    f, r, up = camera_basis(yaw[cam], pitch[cam])                            # (W, 3)
    dx, dy, dz = ((f[:, i:i + 1] + uw * r[:, i:i + 1] + vw * up[:, i:i + 1])[..., None] for i in range(3))
    hit = _ray_prim_t(pc, dx, dy, dz, max_depth)                             # (W, n, k)
    key = _hit_key(hit, prim[:, None, :], _key_bits(p)).min(-1)
    pixels = jnp.full((b * t, th * tw), jnp.iinfo(jnp.int32).max, jnp.int32).at[tile_of].min(key)
    pixels = jax.vmap(functools.partial(_untiled, height=height, width=width, th=th, tw=tw))(
        pixels.reshape(b, t, th * tw))
    return pixels, chunk_end[-1] > n_work


def _planes(origin, d, ceiling_height, max_depth):
    """Floor / ceiling hit t of rays d (..., 3) from origin (3,): (t_floor, t_ceiling), inf = none."""
    inf = jnp.float32(jnp.inf)
    dz, inv = d[..., 2], _safe_inv(d[..., 2])
    t_floor = jnp.where((dz < 0) & (origin[2] > 0), -origin[2] * inv, inf)
    t_ceil = jnp.where((dz > 0) & (origin[2] < ceiling_height), (ceiling_height - origin[2]) * inv, inf)
    ok = lambda t: jnp.where((t > T_MIN) & (t <= max_depth), t, inf)
    return ok(t_floor), ok(t_ceil)


# ----------------------------------------------------------------------------------------------
# Shading.

def _hash2(i, j):
    """Integer lattice hash -> [0, 1). i, j int32 arrays."""
    h = i.astype(jnp.uint32) * jnp.uint32(0x8DA6B343) ^ j.astype(jnp.uint32) * jnp.uint32(0xD8163841)
    h = (h ^ (h >> 13)) * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 16)
    return (h >> 8).astype(jnp.float32) / jnp.float32(1 << 24)


def _value_noise(a, b):
    """Smooth value noise in [0, 1) on the unit lattice."""
    fa, fb = jnp.floor(a), jnp.floor(b)
    ia, ib = fa.astype(jnp.int32), fb.astype(jnp.int32)
    sa, sb = a - fa, b - fb
    sa, sb = sa * sa * (3 - 2 * sa), sb * sb * (3 - 2 * sb)
    n00, n10 = _hash2(ia, ib), _hash2(ia + 1, ib)
    n01, n11 = _hash2(ia, ib + 1), _hash2(ia + 1, ib + 1)
    return (n00 + (n10 - n00) * sa) * (1 - sb) + (n01 + (n11 - n01) * sa) * sb


def material_texture(material, q, n_local):
    """Procedural texture of each material at local surface points q (..., 3) with local normals
    n_local (..., 3). Returns (albedo_gain (...), tint (..., 3) mixed towards SKY, gloss (...)):
    albedo = color * gain, mixed with SKY by `tint`; gloss scales a Blinn highlight.
    Texture coordinates (a, b) are the two local axes across the face's dominant normal axis."""
    an = jnp.abs(n_local)
    top = (an[..., 2] >= an[..., 0]) & (an[..., 2] >= an[..., 1])
    xface = (an[..., 0] > an[..., 1]) & ~top
    a = jnp.where(xface, q[..., 1], q[..., 0])
    b = jnp.where(top, q[..., 1], q[..., 2])
    wood = 0.78 + 0.22 * jnp.sin(2 * jnp.pi * (3.5 * a + 0.6 * jnp.sin(2.3 * b + 1.7 * a))) ** 2
    metal = 0.92 + 0.08 * _hash2(jnp.zeros_like(a, jnp.int32), jnp.floor(b * 160).astype(jnp.int32))
    fabric = 0.86 + 0.14 * ((jnp.floor(a * 25) + jnp.floor(b * 25)) % 2)
    leather = 0.80 + 0.20 * _value_noise(a * 7, b * 7)
    grid = jnp.minimum(jnp.abs(a * 5 - jnp.round(a * 5)), jnp.abs(b * 5 - jnp.round(b * 5)))
    ceramic = jnp.where(grid < 0.04, 0.6, 1.0)
    stone = 0.68 + 0.2 * _value_noise(a * 9, b * 9) + 0.12 * _value_noise(a * 31 + 5, b * 31)
    one = jnp.ones_like(a)
    gain = jnp.stack([wood, metal, fabric, leather, one, ceramic, 1.1 * one, stone], -1)
    gain = jnp.take_along_axis(gain, material[..., None], -1)[..., 0]
    gloss = jnp.asarray([0.1, 0.6, 0.0, 0.15, 0.35, 0.4, 0.5, 0.0], jnp.float32)[material]
    tint = jnp.where(material == GLASS, 0.55, 0.0)
    return gain, tint, gloss


def _normals(kind, q, size):
    """Local outward normals (..., 3) at local surface points q of primitives (kind, size)."""
    box_axis = jnp.argmax(jnp.abs(q) / jnp.maximum(size, 1e-6), -1)
    n_box = jax.nn.one_hot(box_axis, 3) * jnp.sign(q)
    r, hh = size[..., 0], size[..., 1]
    radial = jnp.concatenate([q[..., :2], jnp.zeros_like(q[..., 2:])], -1)
    cap_face = jnp.abs(q[..., 2]) - hh > jnp.linalg.norm(q[..., :2], axis=-1) - r
    n_cyl = jnp.where(cap_face[..., None], jnp.stack([0 * r, 0 * r, jnp.sign(q[..., 2])], -1), radial)
    zc = jnp.clip(q[..., 2], -hh, hh)
    n_cap = q - jnp.stack([0 * r, 0 * r, zc], -1)
    n = jnp.where((kind == BOX)[..., None], n_box, jnp.where((kind == CYLINDER)[..., None], n_cyl, n_cap))
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)


def _shade(packed: PackedScene, origin, d, t, idx, t_floor, t_ceil, max_depth):
    """RGB (..., 3) of rays d (..., 3) given the nearest primitive hit (t, idx) and plane hits."""
    prim_hit = (t <= t_floor) & (t <= t_ceil) & jnp.isfinite(t)
    floor_hit = ~prim_hit & (t_floor <= t_ceil) & jnp.isfinite(t_floor)
    ceil_hit = ~prim_hit & ~floor_hit & jnp.isfinite(t_ceil)
    depth = jnp.minimum(jnp.minimum(t, t_floor), t_ceil)
    p = origin + jnp.where(jnp.isfinite(depth), depth, 0.0)[..., None] * d

    kind, yaw, size = packed.kind[idx], packed.yaw[idx], packed.size[idx]
    cs, sn = jnp.cos(yaw), jnp.sin(yaw)
    rel = p - packed.pos[idx]
    q = jnp.stack([cs * rel[..., 0] + sn * rel[..., 1], -sn * rel[..., 0] + cs * rel[..., 1], rel[..., 2]], -1)
    n_loc = _normals(kind, q, size)
    n_prim = jnp.stack([cs * n_loc[..., 0] - sn * n_loc[..., 1], sn * n_loc[..., 0] + cs * n_loc[..., 1],
                        n_loc[..., 2]], -1)

    # Floor: the room whose rect contains the hit point (empty padding rects contain nothing).
    rect = packed.room_rect
    inside = ((p[..., None, 0] >= rect[:, 0]) & (p[..., None, 0] <= rect[:, 2])
              & (p[..., None, 1] >= rect[:, 1]) & (p[..., None, 1] <= rect[:, 3])
              & (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1]))
    room = jnp.argmax(inside, -1)
    in_room = inside.any(-1)
    floor_color = jnp.where(in_room[..., None], packed.floor_color[room], jnp.asarray(OUTSIDE_FLOOR_COLOR))
    floor_material = jnp.where(in_room, packed.floor_material[room], STONE)

    up = jnp.asarray([0.0, 0.0, 1.0])
    n = jnp.where(prim_hit[..., None], n_prim, jnp.where(floor_hit[..., None], up, -up))
    color = jnp.where(prim_hit[..., None], packed.color[idx],
                      jnp.where(floor_hit[..., None], floor_color, jnp.asarray(CEILING_COLOR)))
    material = jnp.where(prim_hit, packed.material[idx], jnp.where(floor_hit, floor_material, PLASTIC))
    gain, tint, gloss = material_texture(material, jnp.where(prim_hit[..., None], q, p),
                                         jnp.where(prim_hit[..., None], n_loc, n))
    albedo = (color * gain[..., None]) * (1 - tint[..., None]) + jnp.asarray(SKY) * tint[..., None]

    view = -d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    n = n * jnp.where((n * view).sum(-1, keepdims=True) < 0, -1.0, 1.0)     # face the camera
    light = jnp.asarray(LIGHT_DIR) / np.linalg.norm(LIGHT_DIR)
    lambert = jnp.maximum((n * light).sum(-1), 0.0)
    head = (n * view).sum(-1)
    half = (light + view) / jnp.linalg.norm(light + view, axis=-1, keepdims=True)
    spec = gloss * jnp.maximum((n * half).sum(-1), 0.0) ** 24
    rgb = albedo * (AMBIENT + DIFFUSE * lambert + HEADLIGHT * head)[..., None] + 0.35 * spec[..., None]
    hit = prim_hit | floor_hit | ceil_hit
    rgb = jnp.where(hit[..., None], rgb, jnp.asarray(BACKGROUND))
    return jnp.clip(rgb, 0.0, 1.0).astype(jnp.float32)


# ----------------------------------------------------------------------------------------------
# Public entry points.

def _check_packed(packed: PackedScene, batched: bool) -> None:
    lead = 1 if batched else 0
    kind = np.shape(packed.kind)
    if len(kind) != lead + 1:
        raise ValueError(f"render: PackedScene.kind has shape {kind}; expected {'(S, P)' if batched else '(P,)'}"
                         + (" (stack scenes with envs.scene.stack_scenes)" if batched else ""))
    p = kind[lead]
    for name, tail in (("pos", (p, 3)), ("yaw", (p,)), ("size", (p, 3)), ("color", (p, 3)),
                       ("material", (p,)), ("room_rect", None), ("floor_color", None)):
        shape = np.shape(getattr(packed, name))
        if shape[:lead] != kind[:lead] or (tail is not None and shape[lead:] != tail):
            raise ValueError(f"render: PackedScene.{name} has shape {shape}, inconsistent with kind {kind}")


def _check_camera(height, width, hfov_deg, max_depth, method, tile, k, chunk, budget) -> None:
    for name, v in (("height", height), ("width", width), ("tile", tile), ("k", k), ("chunk", chunk)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"render: {name} = {v!r}, expected a positive integer")
    if not 0 < float(hfov_deg) < 180:
        raise ValueError(f"render: hfov_deg = {hfov_deg!r}, expected in (0, 180)")
    if not float(max_depth) > 0:
        raise ValueError(f"render: max_depth = {max_depth!r}, expected > 0")
    if method not in METHODS:
        raise ValueError(f"render: method = {method!r}, expected one of {METHODS}")
    if not float(budget) > 0:
        raise ValueError(f"render: budget = {budget!r}, expected > 0")


def _check_pose(position, yaw, pitch, batch: tuple[int, ...]) -> None:
    """Shapes always; values when concrete (not traced): finite, pitch in [-pi/2, pi/2]."""
    for name, v, want in (("position", position, batch + (3,)), ("yaw", yaw, batch), ("pitch", pitch, batch)):
        if np.shape(v) != want:
            raise ValueError(f"render: {name} has shape {np.shape(v)}, expected {want}")
    for name, v, ok, want in (("position", position, np.isfinite, "finite"), ("yaw", yaw, np.isfinite, "finite"),
                              ("pitch", pitch, lambda x: np.abs(x) <= np.float32(np.pi / 2), "in [-pi/2, pi/2] rad")):
        if isinstance(v, jax.core.Tracer):
            continue
        x = np.asarray(v, np.float64).reshape(-1, 3 if name == "position" else 1)
        bad = np.flatnonzero(~np.all(ok(x), axis=-1))
        if len(bad):
            raise ValueError(f"render: camera {bad[0]}'s {name} = {x[bad[0]].tolist()}: must be {want}")


def _cast_batch(packed, position, yaw, pitch, *, height, width, hfov_deg, max_depth, method, tile, k, chunk,
                budget):
    """Depth pass for B cameras, each with its own (already gathered) scene, leading axis B.
    Returns prim t (B, H, W), prim index (B, H, W), floor t, ceiling t, ray dirs (B, H, W, 3)."""
    d = jax.vmap(functools.partial(pixel_rays, height=height, width=width, hfov_deg=hfov_deg))(yaw, pitch)
    pf = jax.vmap(_prim_frame)(packed, position)

    def brute(_):
        fn = (lambda q, dd: _nearest_brute(q, dd, max_depth)) if method != "scan" else \
            (lambda q, dd: _nearest_scan(q, dd, max_depth, chunk))
        return jax.vmap(fn)(pf, d.reshape(d.shape[0], -1, 3)).reshape(d.shape[:3])

    if method == "cull":
        th, tw = _tile_shape(height, width, tile)
        survivors = functools.partial(_tile_survivors, height=height, width=width, hfov_deg=hfov_deg,
                                      max_depth=max_depth, tile=tile)
        mask = jax.vmap(survivors)(packed, pf, position, yaw, pitch)
        key, overflow = _nearest_worklist(pf, yaw, pitch, mask, height=height, width=width, hfov_deg=hfov_deg,
                                          max_depth=max_depth, th=th, tw=tw, k=k, budget=budget)
        key = jax.lax.cond(overflow, brute, lambda _: key, None)
    else:
        key = brute(None)
    idx, t = _decode_key(key, int(packed.kind.shape[-1]))
    t_floor, t_ceil = jax.vmap(_planes, (0, 0, 0, None))(position, d, packed.ceiling_height, max_depth)
    return t, idx, t_floor, t_ceil, d


def _outputs(packed, position, t, idx, t_floor, t_ceil, d, max_depth, shade: bool, return_ids: bool):
    depth = jnp.minimum(jnp.minimum(t, t_floor), t_ceil)
    prim_id = jnp.where(t < jnp.minimum(t_floor, t_ceil), idx, -1).astype(jnp.int32)
    out = (jnp.where(jnp.isfinite(depth), depth, max_depth).astype(jnp.float32),)
    if shade:
        rgb = jax.vmap(_shade, (0, 0, 0, 0, 0, 0, 0, None))(packed, position, d, t, idx, t_floor, t_ceil, max_depth)
        out = (rgb,) + out
    return out + (prim_id,) if return_ids else out


_STATIC = ("height", "width", "hfov_deg", "max_depth", "method", "tile", "k", "chunk", "budget", "return_ids")


@functools.partial(jax.jit, static_argnames=_STATIC + ("shade",))
def _render_batch_jit(packed, scene_idx, position, yaw, pitch, *, shade, return_ids, max_depth, **kw):
    scenes = jax.tree.map(lambda x: jnp.asarray(x)[scene_idx], packed)
    position, yaw, pitch = (jnp.asarray(x, jnp.float32) for x in (position, yaw, pitch))
    t, idx, t_floor, t_ceil, d = _cast_batch(scenes, position, yaw, pitch, max_depth=max_depth, **kw)
    return _outputs(scenes, position, t, idx, t_floor, t_ceil, d, max_depth, shade, return_ids)


def _run(packed, scene_idx, position, yaw, pitch, *, shade, return_ids, height, width, hfov_deg, max_depth,
         method, tile, k, chunk, budget):
    _check_packed(packed, batched=True)
    _check_camera(height, width, hfov_deg, max_depth, method, tile, k, chunk, budget)
    _check_pose(position, yaw, pitch, np.shape(scene_idx))
    return _render_batch_jit(packed, scene_idx, position, yaw, pitch, height=int(height), width=int(width),
                             hfov_deg=float(hfov_deg), max_depth=float(max_depth), method=method, tile=int(tile),
                             k=int(k), chunk=int(chunk), budget=float(budget), shade=shade, return_ids=return_ids)


def render_batch(packed: PackedScene, scene_idx, position, yaw, pitch, *, height: int, width: int,
                 hfov_deg: float, max_depth: float = 10.0, return_ids: bool = False, method: str = "cull",
                 tile: int = 8, k: int = 8, chunk: int = 32, budget: float = 1.5):
    """Render B cameras in S stacked scenes (`envs.scene.stack_scenes`, leading axis S).

    scene_idx (B,) int: which scene each camera sees; position (B, 3) camera centres (m);
    yaw, pitch (B,) radians. Returns rgb (B, H, W, 3) float32 in [0, 1] and depth (B, H, W) float32
    z-depth (m, max_depth where nothing is hit within it), plus prim_id (B, H, W) int32 (index of
    the visible primitive, -1 for floor, ceiling and misses) when return_ids.
    Depth-pass strategy (module docstring; all give the same images): method "cull" with tile
    (pixels; gcd with H and W is used), k (primitives per work chunk) and budget (work chunks per
    tile on average over the batch; more would overflow to "brute"); "scan" with chunk; "brute".
    Jitted; image size, fov, max_depth and strategy are static. Under an outer vmap the culling's
    overflow test becomes a select that runs both paths: batch through B instead.
    """
    return _run(packed, scene_idx, position, yaw, pitch, shade=True, return_ids=return_ids, height=height,
                width=width, hfov_deg=hfov_deg, max_depth=max_depth, method=method, tile=tile, k=k, chunk=chunk,
                budget=budget)


def render_depth_batch(packed: PackedScene, scene_idx, position, yaw, pitch, *, height: int, width: int,
                       hfov_deg: float, max_depth: float = 10.0, return_ids: bool = False,
                       method: str = "cull", tile: int = 8, k: int = 8, chunk: int = 32, budget: float = 1.5):
    """As `render_batch` without shading: depth (B, H, W) [, prim_id (B, H, W)]."""
    out = _run(packed, scene_idx, position, yaw, pitch, shade=False, return_ids=return_ids, height=height,
               width=width, hfov_deg=hfov_deg, max_depth=max_depth, method=method, tile=tile, k=k, chunk=chunk,
               budget=budget)
    return out if return_ids else out[0]


@functools.partial(jax.jit, static_argnames=("height", "width", "hfov_deg", "max_depth", "tile", "k"))
def cull_work(packed: PackedScene, scene_idx, position, yaw, pitch, *, height: int, width: int, hfov_deg: float,
              max_depth: float = 10.0, tile: int = 8, k: int = 8):
    """Work the "cull" strategy needs for these cameras (arguments as `render_batch`): mean work
    chunks per tile (the batch falls back to "brute" when this exceeds `budget`) and mean
    surviving primitives per tile."""
    scenes = jax.tree.map(lambda x: jnp.asarray(x)[scene_idx], packed)
    pf = jax.vmap(_prim_frame)(scenes, position)
    survivors = functools.partial(_tile_survivors, height=height, width=width, hfov_deg=hfov_deg,
                                  max_depth=max_depth, tile=tile)
    count = jax.vmap(survivors)(scenes, pf, position, yaw, pitch).sum(-1)
    return ((count + k - 1) // k).mean(), count.mean()


def _as_batch_of_one(scene: Scene | PackedScene) -> PackedScene:
    packed = pack_scene(scene) if isinstance(scene, Scene) else scene
    _check_packed(packed, batched=False)
    return jax.tree.map(lambda x: x[None], packed)


def render(scene: Scene | PackedScene, position, yaw, pitch, *, height: int, width: int, hfov_deg: float,
           max_depth: float = 10.0, return_ids: bool = False, **strategy):
    """Render one camera: rgb (H, W, 3) float32 in [0, 1], depth (H, W) float32 z-depth in metres
    (max_depth where nothing is hit within max_depth), and prim_id (H, W) int32 when return_ids.

    scene: a Scene (packed on the fly) or one PackedScene; position (3,) camera centre; yaw, pitch
    scalars in radians. `strategy` passes method / tile / k / chunk / budget to `render_batch`.
    """
    _check_pose(position, yaw, pitch, ())
    out = render_batch(_as_batch_of_one(scene), jnp.zeros((1,), jnp.int32), jnp.asarray(position)[None],
                       jnp.asarray(yaw)[None], jnp.asarray(pitch)[None], height=height, width=width,
                       hfov_deg=hfov_deg, max_depth=max_depth, return_ids=return_ids, **strategy)
    return tuple(x[0] for x in out)


def cast_rays(scene: Scene | PackedScene, position, yaw, pitch, *, height: int, width: int, hfov_deg: float,
              max_depth: float = 10.0, **strategy):
    """Depth pass of one camera: depth (H, W) z-depth in metres and prim_id (H, W) int32 (-1 for
    floor, ceiling and misses), as `render` gives them, without shading."""
    _check_pose(position, yaw, pitch, ())
    depth, prim_id = render_depth_batch(
        _as_batch_of_one(scene), jnp.zeros((1,), jnp.int32), jnp.asarray(position)[None],
        jnp.asarray(yaw)[None], jnp.asarray(pitch)[None], height=height, width=width, hfov_deg=hfov_deg,
        max_depth=max_depth, return_ids=True, **strategy)
    return depth[0], prim_id[0]


def to_uint8(rgb) -> jax.Array:
    """Frames in [0, 1] (any shape) -> uint8, round(clip(rgb) * 255): the one 8-bit conversion
    (observations, goal images, videos, PNGs, VLM data)."""
    return jnp.round(jnp.clip(jnp.asarray(rgb, jnp.float32), 0.0, 1.0) * 255.0).astype(jnp.uint8)


def save_png(path: str, rgb) -> None:
    """Write an RGB frame (H, W, 3) in [0, 1] as an 8-bit PNG."""
    import imageio.v3 as iio

    iio.imwrite(path, np.asarray(to_uint8(rgb)))


# ----------------------------------------------------------------------------------------------
# Benchmark: python -m envs.render --bench [--num-envs 64 256] [--size 32 64] [--methods ...]

def _bench_cameras(scenes: list[Scene], num_envs: int, seed: int = 0):
    """num_envs cameras at 0.88 m, spread over the houses' rooms, random yaw, pitch in +-30 deg."""
    rng = np.random.default_rng(seed)
    idx = np.arange(num_envs, dtype=np.int32) % len(scenes)
    pos = np.zeros((num_envs, 3), np.float32)
    for b, s in enumerate(idx):
        x0, y0, x1, y1 = scenes[s].rooms[rng.integers(len(scenes[s].rooms))].rect
        pos[b] = rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(y0 + 0.3, y1 - 0.3), 0.88
    yaw = rng.uniform(-np.pi, np.pi, num_envs).astype(np.float32)
    pitch = np.radians(rng.uniform(-30, 30, num_envs)).astype(np.float32)
    return idx, pos, yaw, pitch


def bench(num_envs=(64,), sizes=(32, 64), methods=METHODS, depth_only=(False, True), num_houses: int = 4,
          repeats: int = 5, hfov_deg: float = 79.0, k: int = 8, tile: int = 8, chunk: int = 32, budget: float = 1.5,
          seed: int = 0):
    """Time render_batch / render_depth_batch on generated houses; prints one row per setting and
    returns the rows (dicts: method, shade, B, size, P, compile_s, frames_per_s, rays_per_s)."""
    from envs.scene import generate_house, stack_scenes

    scenes = [generate_house(seed + i) for i in range(num_houses)]
    packed = jax.device_put(stack_scenes(scenes))
    p = int(np.shape(packed.kind)[1])
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); {num_houses} houses, P = {p} "
          f"(mean {np.mean([len(s.primitives) for s in scenes]):.0f} real); k = {k}, tile = {tile}, "
          f"budget = {budget}, chunk = {chunk}")
    print(f"{'method':>6} {'out':>5} {'B':>6} {'size':>5} {'compile s':>9} {'ms/batch':>9} {'frames/s':>11} "
          f"{'Mrays/s':>9}")
    rows = []
    for b in num_envs:
        cams = jax.device_put(_bench_cameras(scenes, b, seed))
        for size in sizes:
            chunks, survivors = cull_work(packed, *cams, height=size, width=size, hfov_deg=hfov_deg, tile=tile, k=k)
            print(f"  B = {b}, {size}x{size}: cull needs {float(chunks):.2f} chunks/tile (budget {budget}"
                  f"{'; OVER: cull rows run brute force' if chunks > budget else ''}), "
                  f"{float(survivors):.1f} primitives/tile")
            for method in methods:
                for d_only in depth_only:
                    fn = functools.partial(render_depth_batch if d_only else render_batch, height=size,
                                           width=size, hfov_deg=hfov_deg, method=method, k=k, tile=tile, chunk=chunk,
                                           budget=budget)
                    t = timed(lambda: fn(packed, *cams), repeats)
                    compile_s, dt = t.first_s, t.median_s
                    row = dict(method=method, shade=not d_only, B=b, size=size, P=p, compile_s=compile_s,
                               frames_per_s=b / dt, rays_per_s=b * size * size / dt)
                    rows.append(row)
                    print(f"{method:>6} {'depth' if d_only else 'rgbd':>5} {b:>6} {size:>5} {compile_s:>9.2f} "
                          f"{dt * 1e3:>9.2f} {row['frames_per_s']:>11.0f} {row['rays_per_s'] / 1e6:>9.2f}", flush=True)
    return rows


def bench_mjx_peer(num_envs: int = 64, size: int = 64, repeats: int = 3, hfov_deg: float = 79.0,
                   max_depth: float = 10.0, seed: int = 0) -> dict:
    """Depth of one generated house (seed `seed`) from our culled caster beside MuJoCo MJX's own
    `mjx.ray`, vmapped over every pixel of the same `num_envs` cameras. Prints and returns
    frames/s of both and the share of pixels whose depths agree within 1 cm; `mjx.ray` skips
    cylinders, so the share of our pixels that see a cylinder is printed too."""
    import mujoco
    from mujoco import mjx

    from envs.mjcf import GROUP_PLANES, GROUP_VISUAL, scene_to_mjcf
    from envs.scene import generate_house, stack_scenes

    scene = generate_house(seed)
    packed = jax.device_put(stack_scenes([scene]))
    idx, pos, yaw, pitch = (jax.device_put(x) for x in _bench_cameras([scene], num_envs, seed))
    model = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    m, d = mjx.put_model(model), mjx.put_data(model, data)
    group = tuple(int(g in (GROUP_VISUAL, GROUP_PLANES)) for g in range(6))

    @jax.jit
    def mjx_depth(pos, yaw, pitch):
        rays = jax.vmap(functools.partial(pixel_rays, height=size, width=size, hfov_deg=hfov_deg))(yaw, pitch)
        norm = jnp.linalg.norm(rays, axis=-1)
        o = jnp.broadcast_to(pos[:, None, None], rays.shape).reshape(-1, 3)
        dist, _ = jax.vmap(lambda p, v: mjx.ray(m, d, p, v, group))(o, (rays / norm[..., None]).reshape(-1, 3))
        dist = dist.reshape(norm.shape)
        z = dist / norm
        return jnp.where((dist >= 0) & (z <= max_depth), z, max_depth)

    ours = functools.partial(render_depth_batch, height=size, width=size, hfov_deg=hfov_deg, max_depth=max_depth,
                             return_ids=True)
    out = {}
    for name, fn in (("psljax cull", lambda: ours(packed, idx, pos, yaw, pitch)),
                     ("mjx.ray vmapped", lambda: mjx_depth(pos, yaw, pitch))):
        t = timed(fn, repeats)
        out[name] = dict(result=t.result, compile_s=t.first_s, frames_per_s=num_envs / t.median_s)
    (depth, prim_id), ref = out["psljax cull"]["result"], np.asarray(out["mjx.ray vmapped"]["result"])
    kinds = np.asarray(packed.kind[0])
    prim_id = np.asarray(prim_id)
    cyl = (prim_id >= 0) & (kinds[np.maximum(prim_id, 0)] == CYLINDER)
    agree = np.abs(np.asarray(depth) - ref) <= 0.01
    row = dict(B=num_envs, size=size, P=len(scene.primitives), ours_frames_per_s=out["psljax cull"]["frames_per_s"],
               mjx_frames_per_s=out["mjx.ray vmapped"]["frames_per_s"], agree_1cm=float(agree.mean()),
               agree_1cm_non_cylinder=float(agree[~cyl].mean()), cylinder_pixels=float(cyl.mean()))
    print(f"peer mjx.ray, house {seed} ({row['P']} primitives), B = {num_envs}, {size}x{size} depth: ours "
          f"{row['ours_frames_per_s']:.0f} frames/s (compile {out['psljax cull']['compile_s']:.1f} s), mjx.ray "
          f"{row['mjx_frames_per_s']:.0f} frames/s (compile {out['mjx.ray vmapped']['compile_s']:.1f} s), ratio "
          f"{row['ours_frames_per_s'] / row['mjx_frames_per_s']:.1f}x; depth within 1 cm on "
          f"{100 * row['agree_1cm']:.2f} % of pixels ({100 * row['agree_1cm_non_cylinder']:.2f} % of non-cylinder "
          f"pixels); {100 * row['cylinder_pixels']:.2f} % of pixels see a cylinder", flush=True)
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m envs.render", description=__doc__.splitlines()[0])
    ap.add_argument("--bench", action="store_true", help="time the renderer and print a table")
    ap.add_argument("--num-envs", type=int, nargs="+", default=[64])
    ap.add_argument("--size", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--houses", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--budget", type=float, default=1.5)
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--rgb-only", action="store_true", help="skip the depth-only rows")
    ap.add_argument("--png", help="also save one 128x128 frame of the first camera here")
    ap.add_argument("--peer-mjx", type=int, default=0, metavar="B",
                    help="also time vmapped mjx.ray on B cameras of house 0 beside our caster (depth)")
    ap.add_argument("--json", help="write the bench rows here as JSON")
    args = ap.parse_args(argv)
    if not args.bench and not args.png:
        ap.error("nothing to do: pass --bench and/or --png PATH")
    if args.bench:
        rows = bench(args.num_envs, args.size, args.methods, (False,) if args.rgb_only else (False, True),
                     args.houses, args.repeats, k=args.k, tile=args.tile, chunk=args.chunk, budget=args.budget)
        peers = []

        def save():  # after each part, so that a run cut off by its time limit keeps what it measured
            if args.json:
                write_text(args.json, json.dumps({"device": jax.devices()[0].device_kind, "rows": rows,
                                                  "peer_mjx": peers}, indent=1))
        save()
        for size in args.size if args.peer_mjx else ():
            peers.append(bench_mjx_peer(args.peer_mjx, size, args.repeats))
            save()
    if args.png:
        from envs.scene import generate_house

        scene = generate_house(0)
        idx, pos, yaw, pitch = _bench_cameras([scene], 1)
        rgb, _ = render(scene, pos[0], yaw[0], pitch[0], height=128, width=128, hfov_deg=79.0)
        save_png(args.png, rgb)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
