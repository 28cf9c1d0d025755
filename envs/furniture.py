"""Furniture designs: each object category as a few analytic parts in the object's own frame.

Object frame: origin at the footprint centre on the floor, +x is the object's front (the side a
person faces it from: a sofa's seat, a screen, a wardrobe's doors), +y its left, z up. A design's
footprint is the rectangle |x| <= hx, |y| <= hy, which covers every part. Parts use MuJoCo sizes
(box half extents; cylinder/capsule radius and half height, vertical; sphere radius). The
generator (`envs.scene.generate_house`) yaws and moves designs into rooms and draws attributes from
`PALETTES`; this module knows nothing about rooms.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

RGB = tuple[float, float, float]


class Part(NamedTuple):
    """One primitive of a design, in the object frame (see module docstring)."""

    kind: str
    pos: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    color: RGB
    material: str


class Design(NamedTuple):
    """An object's parts, footprint half extents (hx, hy) in metres and top height in metres."""

    parts: tuple[Part, ...]
    hx: float
    hy: float
    height: float


# Fixed colours of secondary parts.
FOLIAGE: tuple[RGB, ...] = ((0.18, 0.50, 0.16), (0.25, 0.60, 0.20), (0.12, 0.40, 0.14))
SOIL: RGB = (0.30, 0.20, 0.12)
STEM: RGB = (0.35, 0.25, 0.12)
SCREEN: RGB = (0.03, 0.03, 0.05)
LINEN: RGB = (0.95, 0.95, 0.93)
STEEL: RGB = (0.62, 0.63, 0.66)
COUNTERTOP: RGB = (0.35, 0.35, 0.37)

# Size attribute -> scale of an instance's dimensions.
SIZE_SCALE = {"small": 0.85, "medium": 1.0, "large": 1.15}

# Per category: (material, colour names it comes in). Colours name entries of envs.scene.COLORS.
PALETTES: dict[str, tuple[tuple[str, tuple[str, ...]], ...]] = {
    "chair": (("wood", ("brown", "beige", "black", "white")), ("metal", ("gray", "black")),
              ("plastic", ("white", "red", "blue", "yellow", "orange", "green")),
              ("fabric", ("gray", "blue", "green", "teal", "navy"))),
    "bed": (("wood", ("brown", "beige", "white")), ("fabric", ("gray", "blue", "beige", "pink", "navy")),
            ("leather", ("black", "brown")), ("metal", ("black", "white"))),
    "plant": (("ceramic", ("white", "red", "blue", "teal", "orange", "black")),
              ("plastic", ("white", "black", "green", "yellow")), ("stone", ("gray", "beige"))),
    "toilet": (("ceramic", ("white", "white", "white", "beige", "gray")),),
    "tv_monitor": (("plastic", ("black", "gray", "white")), ("metal", ("black", "gray"))),
    "sofa": (("fabric", ("gray", "beige", "blue", "green", "red", "navy", "teal", "brown")),
             ("leather", ("black", "brown", "white"))),
    "table": (("wood", ("brown", "beige", "white", "black")), ("glass", ("white", "teal")),
              ("metal", ("gray", "black")), ("stone", ("white", "gray"))),
    "coffee_table": (("wood", ("brown", "beige", "black")), ("glass", ("white",)), ("stone", ("white", "gray"))),
    "nightstand": (("wood", ("brown", "beige", "white")), ("plastic", ("white", "gray"))),
    "wardrobe": (("wood", ("brown", "beige", "white")), ("plastic", ("white", "gray"))),
    "lamp": (("fabric", ("white", "beige", "yellow", "red")), ("metal", ("black", "gray")),
             ("glass", ("white", "orange"))),
    "tv_stand": (("wood", ("brown", "black", "white")), ("metal", ("black", "gray"))),
    "bookshelf": (("wood", ("brown", "beige", "white", "black")), ("metal", ("gray", "black"))),
    "counter": (("wood", ("white", "beige", "brown")), ("plastic", ("white", "gray", "red", "navy")),
                ("metal", ("gray",))),
    "fridge": (("metal", ("gray", "white", "black")), ("plastic", ("white", "red"))),
    "sink": (("ceramic", ("white", "gray")), ("stone", ("white", "beige"))),
    "bathtub": (("ceramic", ("white", "beige")), ("plastic", ("white", "blue")), ("stone", ("gray",))),
    "desk": (("wood", ("brown", "beige", "white", "black")), ("metal", ("gray", "black")),
             ("plastic", ("white",))),
    "cabinet": (("wood", ("brown", "beige", "white")), ("metal", ("gray",)), ("plastic", ("white", "navy"))),
    "shelf": (("wood", ("brown", "beige", "white")), ("metal", ("black", "gray"))),
}


def _box(x: float, y: float, z0: float, z1: float, dx: float, dy: float, rgb: RGB, mat: str) -> Part:
    """Box with centre (x, y), full extents dx, dy, from height z0 to z1."""
    return Part("box", (x, y, (z0 + z1) / 2), 0.0, (dx / 2, dy / 2, (z1 - z0) / 2), rgb, mat)


def _cylinder(x: float, y: float, z0: float, z1: float, r: float, rgb: RGB, mat: str) -> Part:
    return Part("cylinder", (x, y, (z0 + z1) / 2), 0.0, (r, (z1 - z0) / 2, 0.0), rgb, mat)


def _sphere(x: float, y: float, z: float, r: float, rgb: RGB, mat: str) -> Part:
    return Part("sphere", (x, y, z), 0.0, (r, 0.0, 0.0), rgb, mat)


def _capsule(x: float, y: float, z0: float, z1: float, r: float, rgb: RGB, mat: str) -> Part:
    """Vertical capsule spanning z0..z1 including its caps."""
    return Part("capsule", (x, y, (z0 + z1) / 2), 0.0, (r, (z1 - z0) / 2 - r, 0.0), rgb, mat)


def _shade(rgb: RGB, f: float) -> RGB:
    return tuple(min(1.0, c * f) for c in rgb)


def _legs(dx: float, dy: float, z1: float, t: float, rgb: RGB, mat: str) -> list[Part]:
    """Four square legs of side t under a top of extents dx, dy, from the floor to z1."""
    return [_box(sx * (dx / 2 - t / 2), sy * (dy / 2 - t / 2), 0.0, z1, t, t, rgb, mat)
            for sx in (-1, 1) for sy in (-1, 1)]


def _leg_style(rgb: RGB, mat: str) -> tuple[RGB, str]:
    """Legs share wood/plastic/metal with the body; upholstered pieces stand on steel."""
    return (rgb, mat) if mat in ("wood", "plastic", "metal") else (STEEL, "metal")


def chair(rng, s, rgb, mat) -> Design:
    d = w = 0.46 * s
    seat = 0.45
    leg_rgb, leg_mat = _leg_style(rgb, mat)
    parts = [_box(0.0, 0.0, seat - 0.05, seat, d, w, rgb, mat)]
    parts += _legs(d, w, seat - 0.05, 0.04, leg_rgb, leg_mat)
    parts.append(_box(-d / 2 + 0.025, 0.0, seat, seat + 0.45 * s, 0.05, w, rgb, mat))
    return Design(tuple(parts), d / 2, w / 2, seat + 0.45 * s)


def bed(rng, s, rgb, mat) -> Design:
    length = 2.0 * min(s, 1.05)
    w = float(rng.choice([0.95, 1.45, 1.65])) * s
    top = 0.52
    parts = [
        _box(0.0, 0.0, 0.0, 0.3, length, w, rgb, mat),
        _box(0.04, 0.0, 0.3, top, length - 0.16, w - 0.06, rgb, "fabric"),
        _box(-length / 2 + 0.04, 0.0, 0.0, 1.0, 0.08, w, rgb, mat),
    ]
    n_pillows = 1 if w < 1.2 else 2
    pw = (w - 0.2) / n_pillows
    for k in range(n_pillows):
        y = -w / 2 + 0.1 + pw * (k + 0.5)
        parts.append(_box(-length / 2 + 0.3, y, top, top + 0.12, 0.35, pw - 0.06, LINEN, "fabric"))
    return Design(tuple(parts), length / 2, w / 2, 1.0)


def sofa(rng, s, rgb, mat) -> Design:
    w = float(rng.uniform(1.7, 2.2)) * s
    d = 0.85 * min(s, 1.05)
    arm, back = 0.18, 0.2
    parts = [
        _box(0.0, 0.0, 0.0, 0.38, d, w - 2 * arm, rgb, mat),
        _box(-d / 2 + back / 2, 0.0, 0.38, 0.85, back, w - 2 * arm, rgb, mat),
        _box(0.0, w / 2 - arm / 2, 0.0, 0.62, d, arm, rgb, mat),
        _box(0.0, -w / 2 + arm / 2, 0.0, 0.62, d, arm, rgb, mat),
    ]
    cw = (w - 2 * arm) / 2
    for sy in (-1, 1):
        parts.append(_box(back / 2, sy * cw / 2, 0.38, 0.48, d - back, cw - 0.02, _shade(rgb, 1.1), mat))
    return Design(tuple(parts), d / 2, w / 2, 0.85)


def plant(rng, s, rgb, mat) -> Design:
    r = 0.15 * s
    pot = 0.32 * s
    stem_top = pot + float(rng.uniform(0.3, 0.6)) * s
    parts = [
        _cylinder(0.0, 0.0, 0.0, pot, r, rgb, mat),
        _cylinder(0.0, 0.0, pot, pot + 0.01, r - 0.015, SOIL, "stone"),
        _capsule(0.0, 0.0, pot, stem_top, 0.025, STEM, "wood"),
    ]
    n = int(rng.integers(2, 4))
    reach = r
    top = stem_top
    for k in range(n):
        fr = float(rng.uniform(0.13, 0.2)) * s
        ang = 2 * np.pi * k / n + float(rng.uniform(-0.3, 0.3))
        off = 0.09 * s if n > 1 else 0.0
        x, y = off * np.cos(ang), off * np.sin(ang)
        z = stem_top - 0.05 + float(rng.uniform(-0.08, 0.1)) * s
        parts.append(_sphere(x, y, z, fr, FOLIAGE[k % len(FOLIAGE)], "fabric"))
        reach = max(reach, abs(x) + fr, abs(y) + fr)
        top = max(top, z + fr)
    return Design(tuple(parts), reach, reach, top)


def toilet(rng, s, rgb, mat) -> Design:
    d, w = 0.68 * s, 0.42 * s
    tank_d = 0.2 * s
    r = 0.19 * s
    bx = d / 2 - r
    parts = [
        _box(-d / 2 + tank_d / 2, 0.0, 0.0, 0.8, tank_d, w, rgb, mat),
        _cylinder(bx, 0.0, 0.0, 0.38, r, rgb, mat),
        _cylinder(bx, 0.0, 0.38, 0.42, r, _shade(rgb, 1.05), "plastic"),
    ]
    return Design(tuple(parts), d / 2, max(w / 2, r), 0.8)


def screen(rng, s, rgb, mat, *, width: float, height: float) -> Design:
    """A television or monitor: stand base, neck, casing and a dark screen facing +x."""
    w, h = width * s, height * s
    base_d, neck = 0.22 * s, 0.12
    parts = [
        _box(0.0, 0.0, 0.0, 0.02, base_d, min(0.35, w) * 0.8, rgb, mat),
        _box(-0.02, 0.0, 0.02, neck, 0.04, 0.06, rgb, mat),
        _box(-0.02, 0.0, neck, neck + h, 0.05, w, rgb, mat),
        _box(0.0075, 0.0, neck + 0.02, neck + h - 0.02, 0.01, w - 0.04, SCREEN, "glass"),
    ]
    return Design(tuple(parts), base_d / 2, w / 2, neck + h)


def tv(rng, s, rgb, mat) -> Design:
    return screen(rng, s, rgb, mat, width=float(rng.uniform(0.9, 1.3)), height=0.6)


def monitor(rng, s, rgb, mat) -> Design:
    return screen(rng, s, rgb, mat, width=0.55, height=0.34)


def table(rng, s, rgb, mat, *, length: float, width: float, height: float) -> Design:
    """Top slab on four legs; the length runs along y."""
    d, w = width * s, length * s
    leg_rgb, leg_mat = _leg_style(rgb, mat)
    if mat == "glass":
        leg_rgb, leg_mat = STEEL, "metal"
    parts = [_box(0.0, 0.0, height - 0.04, height, d, w, rgb, mat)]
    parts += _legs(d - 0.06, w - 0.06, height - 0.04, 0.05, leg_rgb, leg_mat)
    return Design(tuple(parts), d / 2, w / 2, height)


def dining_table(rng, s, rgb, mat) -> Design:
    return table(rng, s, rgb, mat, length=float(rng.uniform(1.2, 1.7)), width=0.85, height=0.75)


def kitchen_table(rng, s, rgb, mat) -> Design:
    return table(rng, s, rgb, mat, length=float(rng.uniform(0.8, 1.1)), width=0.7, height=0.75)


def coffee_table(rng, s, rgb, mat) -> Design:
    return table(rng, s, rgb, mat, length=float(rng.uniform(0.9, 1.2)), width=0.5, height=0.42)


def nightstand(rng, s, rgb, mat) -> Design:
    d, w, h = 0.4 * s, 0.45 * s, 0.55 * s
    parts = (
        _box(0.0, 0.0, 0.0, h, d, w, rgb, mat),
        _box(d / 2 + 0.005, 0.0, h * 0.55, h - 0.04, 0.01, w - 0.06, _shade(rgb, 0.8), mat),
    )
    return Design(parts, d / 2 + 0.01, w / 2, h)


def wardrobe(rng, s, rgb, mat) -> Design:
    d, w, h = 0.6, float(rng.uniform(1.0, 1.6)) * s, 2.0
    door = _shade(rgb, 0.9)
    parts = [_box(0.0, 0.0, 0.0, h, d, w, rgb, mat)]
    for sy in (-1, 1):
        parts.append(_box(d / 2 + 0.005, sy * w / 4, 0.05, h - 0.05, 0.01, w / 2 - 0.03, door, mat))
    return Design(tuple(parts), d / 2 + 0.01, w / 2, h)


def lamp(rng, s, rgb, mat) -> Design:
    h = 1.5 * s
    r = 0.2 * s
    parts = (
        _cylinder(0.0, 0.0, 0.0, 0.03, 0.15, STEEL, "metal"),
        _cylinder(0.0, 0.0, 0.03, h - 0.2, 0.015, STEEL, "metal"),
        _cylinder(0.0, 0.0, h - 0.3, h, r, rgb, mat),
    )
    return Design(parts, max(r, 0.15), max(r, 0.15), h)


def _cabinet(d: float, w: float, h: float, rgb: RGB, mat: str, doors: int) -> list[Part]:
    """A closed box of extents d, w, h with `doors` front panels."""
    parts = [_box(0.0, 0.0, 0.0, h, d, w, rgb, mat)]
    dw = w / doors
    for k in range(doors):
        y = -w / 2 + dw * (k + 0.5)
        parts.append(_box(d / 2 + 0.005, y, 0.06, h - 0.04, 0.01, dw - 0.03, _shade(rgb, 0.85), mat))
    return parts


def tv_stand(rng, s, rgb, mat) -> Design:
    d, w, h = 0.45, float(rng.uniform(1.2, 1.6)) * s, 0.5
    return Design(tuple(_cabinet(d, w, h, rgb, mat, 2)), d / 2 + 0.01, w / 2, h)


def cabinet(rng, s, rgb, mat) -> Design:
    d, w, h = 0.45, float(rng.uniform(0.8, 1.2)) * s, 0.9 * s
    return Design(tuple(_cabinet(d, w, h, rgb, mat, 2)), d / 2 + 0.01, w / 2, h)


def _open_shelf(d: float, w: float, h: float, boards: int, rgb: RGB, mat: str, back: bool) -> list[Part]:
    """Two side panels and `boards` horizontal boards (bottom and top included), optional back."""
    t = 0.03
    parts = [_box(0.0, sy * (w / 2 - t / 2), 0.0, h, d, t, rgb, mat) for sy in (-1, 1)]
    for k in range(boards):
        z = (h - t) * k / (boards - 1)
        parts.append(_box(0.0, 0.0, z, z + t, d, w - 2 * t, rgb, mat))
    if back:
        parts.append(_box(-d / 2 + 0.01, 0.0, 0.0, h, 0.02, w - 2 * t, _shade(rgb, 0.8), mat))
    return parts


def bookshelf(rng, s, rgb, mat) -> Design:
    d, w, h = 0.35, float(rng.uniform(0.8, 1.2)) * s, 1.8 * s
    return Design(tuple(_open_shelf(d, w, h, 4, rgb, mat, back=True)), d / 2, w / 2, h)


def shelf(rng, s, rgb, mat) -> Design:
    d, w, h = 0.32, float(rng.uniform(0.7, 1.0)) * s, 0.9 * s
    return Design(tuple(_open_shelf(d, w, h, 3, rgb, mat, back=False)), d / 2, w / 2, h)


def counter(rng, s, rgb, mat) -> Design:
    d, w, h = 0.6, float(rng.uniform(1.2, 2.2)) * s, 0.88
    parts = (
        _box(-0.01, 0.0, 0.0, h, d - 0.02, w, rgb, mat),
        _box(0.0, 0.0, h, h + 0.04, d, w, COUNTERTOP, "stone"),
    )
    return Design(parts, d / 2, w / 2, h + 0.04)


def fridge(rng, s, rgb, mat) -> Design:
    d, w, h = 0.65, 0.7 * s, 1.8 * s
    door = _shade(rgb, 0.93)
    parts = (
        _box(0.0, 0.0, 0.0, h, d, w, rgb, mat),
        _box(d / 2 + 0.005, 0.0, h * 0.62, h - 0.02, 0.01, w - 0.02, door, mat),
        _box(d / 2 + 0.005, 0.0, 0.05, h * 0.62 - 0.02, 0.01, w - 0.02, door, mat),
        _box(d / 2 + 0.02, w / 2 - 0.08, h * 0.35, h * 0.85, 0.02, 0.03, STEEL, "metal"),
    )
    return Design(parts, d / 2 + 0.03, w / 2, h)


def sink(rng, s, rgb, mat) -> Design:
    d, w, h = 0.5, float(rng.uniform(0.6, 0.9)) * s, 0.82
    parts = (
        _box(0.0, 0.0, 0.0, h, d, w, rgb, mat),
        _box(0.03, 0.0, h, h + 0.06, d - 0.12, w - 0.14, LINEN, "ceramic"),
        _cylinder(-d / 2 + 0.06, 0.0, h, h + 0.25, 0.02, STEEL, "metal"),
    )
    return Design(parts, d / 2, w / 2, h + 0.25)


def bathtub(rng, s, rgb, mat) -> Design:
    d, w, h, t = 0.75, float(rng.uniform(1.5, 1.7)) * min(s, 1.05), 0.55, 0.08
    parts = [_box(0.0, 0.0, 0.0, 0.12, d, w, rgb, mat)]
    parts += [_box(sx * (d / 2 - t / 2), 0.0, 0.12, h, t, w, rgb, mat) for sx in (-1, 1)]
    parts += [_box(0.0, sy * (w / 2 - t / 2), 0.12, h, d - 2 * t, t, rgb, mat) for sy in (-1, 1)]
    return Design(tuple(parts), d / 2, w / 2, h)


def desk(rng, s, rgb, mat) -> Design:
    d, w, h, t = 0.65, float(rng.uniform(1.1, 1.6)) * s, 0.75, 0.04
    parts = (
        _box(0.0, 0.0, h - t, h, d, w, rgb, mat),
        _box(0.0, w / 2 - t / 2, 0.0, h - t, d - 0.04, t, rgb, mat),
        _box(0.0, -w / 2 + t / 2, 0.0, h - t, d - 0.04, t, rgb, mat),
        _box(-d / 2 + 0.05, 0.0, 0.3, h - t, 0.02, w - 2 * t, _shade(rgb, 0.85), mat),
    )
    return Design(parts, d / 2, w / 2, h)


# Category -> builder(rng, scale, rgb, material) -> Design. Keyed by builder name where one
# category has several shapes (tables, screens).
BUILDERS: dict[str, Callable[..., Design]] = {
    "chair": chair, "bed": bed, "sofa": sofa, "plant": plant, "toilet": toilet, "tv": tv,
    "monitor": monitor, "dining_table": dining_table, "kitchen_table": kitchen_table,
    "coffee_table": coffee_table, "nightstand": nightstand, "wardrobe": wardrobe, "lamp": lamp,
    "tv_stand": tv_stand, "cabinet": cabinet, "bookshelf": bookshelf, "shelf": shelf,
    "counter": counter, "fridge": fridge, "sink": sink, "bathtub": bathtub, "desk": desk,
}
# Builder name -> object category recorded in the scene.
CATEGORY_OF = {name: name for name in BUILDERS} | {
    "tv": "tv_monitor", "monitor": "tv_monitor", "dining_table": "table", "kitchen_table": "table",
}
