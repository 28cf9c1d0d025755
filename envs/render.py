"""Batched RGB-D ray caster over analytic primitives (boxes, vertical cylinders, spheres, vertical
capsules) plus the floor and ceiling planes, in pure JAX.

Camera model (DESIGN.md): pixel (r, c), row 0 at the top, casts the ray p(t) = o + t * d with
    d = forward + u * right + v * up,  u = (2 (c + 0.5) / W - 1) tan(hfov / 2),
                                       v = (1 - 2 (r + 0.5) / H) tan(hfov / 2) H / W,
forward = (cos(pitch) cos(yaw), cos(pitch) sin(yaw), sin(pitch)), right = (sin(yaw), -cos(yaw), 0),
up = right x forward (world-up when pitch = 0; DESIGN.md's `forward x right` points down). Because d has forward component 1, the ray parameter t of a hit IS its
z-depth (distance along the optical axis), and the Euclidean ray length is t * |d|.

Hit rule: a pixel sees the nearest surface crossing with 1e-4 m < t <= max_depth (t = z-depth).
Every primitive is convex, so a ray meets it in one interval [t_in, t_out]; the crossing is t_in,
or t_out when the camera is inside (t_in <= 0 < t_out), as `mujoco.mj_ray` does. Nothing within
max_depth is a miss: depth = max_depth, primitive id -1, rgb = BACKGROUND. Floor (z = 0) and
ceiling (z = ceiling_height) are seen from between them; their primitive id is -1 too.

Two passes per frame: (1) depth pass: nearest t and primitive index per ray (the only part whose
cost grows with the number of primitives); (2) shading: gather the winner's parameters, normal,
procedural material texture and Lambert + ambient + headlight lighting, once per pixel.
The depth pass has three strategies, all exact (tests check they agree):
  "brute"  every ray against every primitive, one fused min over P;
  "scan"   the same in chunks of `chunk` primitives with a running minimum (bounded memory);
  "cull"   per camera, the image is cut into tiles; each tile's frustum (4 side planes + far
           plane at max_depth) is tested against every primitive's oriented bounding box and the
           first K survivors are the tile's candidates, so each ray tests K primitives, not P.
           If any tile of the batch has more than K survivors, the batch falls back to "brute".
"""
from __future__ import annotations

import argparse
import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import BOX, CAPSULE, CYLINDER, MATERIALS, SPHERE, PackedScene, Scene, pack_scene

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


def _ray_prim_t(pf: dict, dx, dy, dz, max_depth):
    """Hit parameter t of rays (world directions dx, dy, dz) against primitives `pf` (from
    `_prim_frame`, arrays broadcast against the rays); +inf where there is no hit in
    (T_MIN, max_depth]. Slab test for boxes; for round kinds the infinite vertical cylinder
    x^2 + y^2 = r^2 clipped by the z slab, united with the end spheres at z = +-half_height for
    capsules and spheres (intervals: empty = (inf, -inf), intersection = (max, min), union = (min, max)).
    """
    inf = jnp.float32(jnp.inf)
    ox, oy, oz = pf["ox"], pf["oy"], pf["oz"]
    lx = pf["cs"] * dx + pf["sn"] * dy
    ly = -pf["sn"] * dx + pf["cs"] * dy
    inv_z = _safe_inv(dz)

    def slab(o, e, inv):
        t1, t2 = (-e - o) * inv, (e - o) * inv
        return jnp.minimum(t1, t2), jnp.maximum(t1, t2)

    lo_z, hi_z = slab(oz, pf["ez"], inv_z)
    lo_x, hi_x = slab(ox, pf["hx"], _safe_inv(lx))
    lo_y, hi_y = slab(oy, pf["hy"], _safe_inv(ly))
    box_in = jnp.maximum(jnp.maximum(lo_x, lo_y), lo_z)
    box_out = jnp.minimum(jnp.minimum(hi_x, hi_y), hi_z)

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


def _nearest_brute(pf, d, max_depth):
    """Nearest primitive hit of rays d (N, 3) against all P primitives: (t (N,), index (N,))."""
    t = _ray_prim_t(jax.tree.map(lambda x: x[None, :], pf), d[:, 0:1], d[:, 1:2], d[:, 2:3], max_depth)
    return t.min(-1), jnp.argmin(t, -1).astype(jnp.int32)


def _nearest_scan(pf, d, max_depth, chunk: int):
    """As `_nearest_brute`, over chunks of `chunk` primitives with a running minimum."""
    p = pf["kind"].shape[0]
    n_chunks = -(-p // chunk)
    pad = n_chunks * chunk - p
    padded = {k: jnp.pad(v, (0, pad), constant_values=-1 if k == "kind" else 0) for k, v in pf.items()}
    chunks = jax.tree.map(lambda x: x.reshape(n_chunks, 1, chunk), padded)
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]

    def body(carry, xs):
        best_t, best_i = carry
        pc, start = xs
        t = _ray_prim_t(pc, dx, dy, dz, max_depth)
        tc, ic = t.min(-1), jnp.argmin(t, -1).astype(jnp.int32) + start
        better = tc < best_t
        return (jnp.where(better, tc, best_t), jnp.where(better, ic, best_i)), None

    n = d.shape[0]
    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))
    starts = jnp.arange(n_chunks, dtype=jnp.int32) * chunk
    (t, i), _ = jax.lax.scan(body, init, (chunks, starts))
    return t, i


def _tile_shape(height: int, width: int, tile: int) -> tuple[int, int]:
    return math.gcd(height, tile), math.gcd(width, tile)


def _tile_candidates(packed: PackedScene, origin, yaw, pitch, *, height, width, hfov_deg, max_depth,
                     tile, k):
    """Frustum cull of one camera: candidate primitive indices (T, k) per image tile (P = none)
    and the number of primitives that survived in each tile (T,). Tiles are th x tw pixels,
    row-major. A primitive survives a tile if its oriented bounding box is not entirely outside
    one of the tile's four side planes or beyond the far plane z-depth = max_depth."""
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
    ok = (kind >= 0) & (near_f <= max_depth + margin)
    mask = (row_ok[:, None, :] & col_ok[None, :, :] & ok).reshape(-1, kind.shape[0])   # (T, P)
    p = kind.shape[0]
    cand = jax.vmap(lambda m: jnp.nonzero(m, size=k, fill_value=p)[0])(mask).astype(jnp.int32)
    return cand, mask.sum(-1)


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


def _nearest_culled(pf, d_img, cand, *, max_depth, th, tw):
    """Nearest hit of the image rays d_img (H, W, 3) against each tile's candidates (T, K)."""
    height, width = d_img.shape[:2]
    d = _tiled(d_img, th, tw)                                                     # (T, n, 3)
    sentinel = {k: jnp.concatenate([v, jnp.full((1,), -1 if k == "kind" else 0, v.dtype)]) for k, v in pf.items()}
    pc = jax.tree.map(lambda x: x[cand][:, None, :], sentinel)                    # (T, 1, K)
    t = _ray_prim_t(pc, d[..., 0:1], d[..., 1:2], d[..., 2:3], max_depth)         # (T, n, K)
    j = jnp.argmin(t, -1)
    idx = jnp.take_along_axis(cand, j, -1)
    return _untiled(t.min(-1), height, width, th, tw), _untiled(idx, height, width, th, tw)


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
    wood = 0.78 + 0.22 * jnp.sin(2 * jnp.pi * (7.0 * a + 0.8 * jnp.sin(3.1 * b + 1.7 * a))) ** 2
    metal = 0.92 + 0.08 * _hash2(jnp.zeros_like(a, jnp.int32), jnp.floor(b * 160).astype(jnp.int32))
    fabric = 0.86 + 0.14 * ((jnp.floor(a * 40) + jnp.floor(b * 40)) % 2)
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


def _check_camera(height, width, hfov_deg, max_depth, method, tile, k, chunk) -> None:
    for name, v in (("height", height), ("width", width), ("tile", tile), ("k", k), ("chunk", chunk)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"render: {name} = {v!r}, expected a positive integer")
    if not 0 < float(hfov_deg) < 180:
        raise ValueError(f"render: hfov_deg = {hfov_deg!r}, expected in (0, 180)")
    if not float(max_depth) > 0:
        raise ValueError(f"render: max_depth = {max_depth!r}, expected > 0")
    if method not in METHODS:
        raise ValueError(f"render: method = {method!r}, expected one of {METHODS}")


def _check_pose(position, yaw, pitch, batch: tuple[int, ...]) -> None:
    for name, v, want in (("position", position, batch + (3,)), ("yaw", yaw, batch), ("pitch", pitch, batch)):
        if np.shape(v) != want:
            raise ValueError(f"render: {name} has shape {np.shape(v)}, expected {want}")


def _cast_batch(packed, position, yaw, pitch, *, height, width, hfov_deg, max_depth, method, tile, k, chunk):
    """Depth pass for B cameras, each with its own (already gathered) scene, leading axis B.
    Returns prim t (B, H, W), prim index (B, H, W), floor t, ceiling t, ray dirs (B, H, W, 3)."""
    d = jax.vmap(functools.partial(pixel_rays, height=height, width=width, hfov_deg=hfov_deg))(yaw, pitch)
    pf = jax.vmap(_prim_frame)(packed, position)

    def brute(_):
        fn = (lambda q, dd: _nearest_brute(q, dd, max_depth)) if method != "scan" else \
            (lambda q, dd: _nearest_scan(q, dd, max_depth, chunk))
        t, i = jax.vmap(fn)(pf, d.reshape(d.shape[0], -1, 3))
        return t.reshape(d.shape[:3]), i.reshape(d.shape[:3])

    if method == "cull":
        th, tw = _tile_shape(height, width, tile)
        cull = functools.partial(_tile_candidates, height=height, width=width, hfov_deg=hfov_deg,
                                 max_depth=max_depth, tile=tile, k=k)
        cand, count = jax.vmap(cull)(packed, position, yaw, pitch)

        def culled(_):
            return jax.vmap(functools.partial(_nearest_culled, max_depth=max_depth, th=th, tw=tw))(pf, d, cand)

        t, idx = jax.lax.cond(jnp.any(count > k), brute, culled, None)
    else:
        t, idx = brute(None)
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


_STATIC = ("height", "width", "hfov_deg", "max_depth", "method", "tile", "k", "chunk", "return_ids")


@functools.partial(jax.jit, static_argnames=_STATIC + ("shade",))
def _render_batch_jit(packed, scene_idx, position, yaw, pitch, *, shade, return_ids, max_depth, **kw):
    scenes = jax.tree.map(lambda x: jnp.asarray(x)[scene_idx], packed)
    position, yaw, pitch = (jnp.asarray(x, jnp.float32) for x in (position, yaw, pitch))
    t, idx, t_floor, t_ceil, d = _cast_batch(scenes, position, yaw, pitch, max_depth=max_depth, **kw)
    return _outputs(scenes, position, t, idx, t_floor, t_ceil, d, max_depth, shade, return_ids)


def render_batch(packed: PackedScene, scene_idx, position, yaw, pitch, *, height: int, width: int,
                 hfov_deg: float, max_depth: float = 10.0, return_ids: bool = False, method: str = "cull",
                 tile: int = 8, k: int = 32, chunk: int = 32):
    """Render B cameras in S stacked scenes (`envs.scene.stack_scenes`, leading axis S).

    scene_idx (B,) int: which scene each camera sees; position (B, 3) camera centres (m);
    yaw, pitch (B,) radians. Returns rgb (B, H, W, 3) float32 in [0, 1] and depth (B, H, W) float32
    z-depth (m, max_depth where nothing is hit within it), plus prim_id (B, H, W) int32 (index of
    the visible primitive, -1 for floor, ceiling and misses) when return_ids. `method`, `tile`, `k`
    and `chunk` choose the depth-pass strategy (module docstring); all give the same images.
    Jitted; image size, fov, max_depth and strategy are static.
    """
    _check_packed(packed, batched=True)
    _check_camera(height, width, hfov_deg, max_depth, method, tile, k, chunk)
    _check_pose(position, yaw, pitch, np.shape(scene_idx))
    return _render_batch_jit(packed, scene_idx, position, yaw, pitch, height=height, width=width,
                             hfov_deg=float(hfov_deg), max_depth=float(max_depth), method=method, tile=tile,
                             k=k, chunk=chunk, shade=True, return_ids=return_ids)


def render_depth_batch(packed: PackedScene, scene_idx, position, yaw, pitch, *, height: int, width: int,
                       hfov_deg: float, max_depth: float = 10.0, return_ids: bool = False,
                       method: str = "cull", tile: int = 8, k: int = 32, chunk: int = 32):
    """As `render_batch` without shading: depth (B, H, W) [, prim_id (B, H, W)]."""
    _check_packed(packed, batched=True)
    _check_camera(height, width, hfov_deg, max_depth, method, tile, k, chunk)
    _check_pose(position, yaw, pitch, np.shape(scene_idx))
    out = _render_batch_jit(packed, scene_idx, position, yaw, pitch, height=height, width=width,
                            hfov_deg=float(hfov_deg), max_depth=float(max_depth), method=method, tile=tile,
                            k=k, chunk=chunk, shade=False, return_ids=return_ids)
    return out if return_ids else out[0]


def _as_batch_of_one(scene: Scene | PackedScene) -> PackedScene:
    packed = pack_scene(scene) if isinstance(scene, Scene) else scene
    _check_packed(packed, batched=False)
    return jax.tree.map(lambda x: x[None], packed)


def render(scene: Scene | PackedScene, position, yaw, pitch, *, height: int, width: int, hfov_deg: float,
           max_depth: float = 10.0, return_ids: bool = False, **strategy):
    """Render one camera: rgb (H, W, 3) float32 in [0, 1], depth (H, W) float32 z-depth in metres
    (max_depth where nothing is hit within max_depth), and prim_id (H, W) int32 when return_ids.

    scene: a Scene (packed on the fly) or one PackedScene; position (3,) camera centre; yaw, pitch
    scalars in radians. `strategy` passes method / tile / k / chunk to `render_batch`.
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


def save_png(path: str, rgb) -> None:
    """Write an RGB frame (H, W, 3) in [0, 1] as an 8-bit PNG."""
    import imageio.v3 as iio

    iio.imwrite(path, (np.clip(np.asarray(rgb), 0, 1) * 255 + 0.5).astype(np.uint8))
