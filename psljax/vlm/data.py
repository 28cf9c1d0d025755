"""Image-caption pairs rendered from procedural houses, for contrastive pretraining and zero-shot tests.

Views (`sample_views`): per object instance, cameras in its room at 0.3-3 m beyond its footprint,
aimed at its bbox centre with yaw/pitch jitter (so objects appear small, off-centre, partly hidden
behind others), camera height 0.88 m (the agent's) half of the time, else 0.4-1.6 m; plus random
cameras looking anywhere (walls, floors, empty corners). Rendered with `envs.render.render_batch`
(primitive ids on), each view is labelled by the object covering most of its central half
(`label_views`), or, when no object covers MIN_OBJECT_FRACTION of it, as a wall (structure covers
at least half) or a room. A label's captions come from the scene's attributes (`object_captions`,
`background_captions`); training draws one of the CAPTIONS_PER_LABEL at random each step.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from envs import episodes
from envs.render import render_batch, to_uint8
from envs.scene import STRUCTURE, Scene, SceneObject, generate_house, stack_scenes

AGENT_HFOV = 79.0            # deg, the agent's camera (REFERENCE.md)
AGENT_HEIGHT = 0.88          # m
MIN_OBJECT_FRACTION = 0.12   # of the central half's pixels an object needs to label a view
CAPTIONS_PER_LABEL = 12
WALL, ROOM = -1, -2          # label object ids of background views (WALL = envs.scene.STRUCTURE)
RANDOM_VIEW_FRACTION = 0.2   # of a house's views, cameras looking anywhere
_CLEARANCE = 0.15            # m between a camera and any footprint or wall


class Views(NamedTuple):
    """Cameras of one house: position (N, 3) m, yaw (N,), pitch (N,) rad."""

    position: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray


def category_prompt(category: str) -> str:
    return f"a photo of a {episodes.category_text(category)}"


def color_prompt(color: str) -> str:
    return f"a {color} object"


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


def material_prompt(material: str) -> str:
    return f"{_article(material)} {material} object"


def object_captions(scene: Scene, obj: SceneObject) -> list[str]:
    """CAPTIONS_PER_LABEL captions of an instance, from its category, colour, material, size, room
    and neighbours (envs.episodes.describe); windows are named without their colour."""
    text = episodes.describe(scene, obj)
    facts = text["facts"]
    cat, mat, size, room = episodes.category_text(obj.category), obj.material, obj.size, facts["room"]
    caps = [f"a {cat}", category_prompt(obj.category), f"a {mat} {cat}", material_prompt(mat),
            f"a {cat} in the {room}", f"a {size} {cat}", text["intrinsic_attributes"],
            f"{text['intrinsic_attributes']} {text['extrinsic_attributes']}"]
    if obj.category in episodes.UNCOLOURED:
        caps += [f"a photo of a {mat} {cat}", f"a {cat} {text['extrinsic_attributes']}", f"a {cat}",
                 category_prompt(obj.category)]
    else:
        col = obj.color
        caps += [f"a {col} {cat}", f"a {col} {mat} {cat}", color_prompt(col), f"a photo of a {col} {cat}"]
    return caps


def background_captions(room_type: str, wall: bool) -> list[str]:
    """Captions of a view that no object dominates, in a room of `room_type`."""
    if wall:
        caps = ["a wall", "a photo of a wall", "a plain wall", f"a wall of the {room_type}"]
    else:
        caps = ["a room", "a photo of a room", "an empty room", "a floor"]
    caps += [f"the {room_type}", f"a photo of the {room_type}", f"{_article(room_type)} {room_type}",
             f"inside the {room_type}"]
    return (caps * 2)[:CAPTIONS_PER_LABEL]


def _free(scene: Scene, xy: np.ndarray, rooms=None) -> np.ndarray:
    """(N,) bool: xy lies inside one of `rooms` (default all; clear of its walls) and outside every
    object's footprint bbox."""
    inside = np.zeros(len(xy), bool)
    for room in scene.rooms if rooms is None else rooms:
        x0, y0, x1, y1 = room.rect
        m = _CLEARANCE + 0.05
        inside |= (xy[:, 0] > x0 + m) & (xy[:, 0] < x1 - m) & (xy[:, 1] > y0 + m) & (xy[:, 1] < y1 - m)
    for obj in scene.objects:
        lo, hi = np.asarray(obj.bbox)[:, :2] + [[-_CLEARANCE] * 2, [_CLEARANCE] * 2]
        inside &= ~np.all((xy > lo) & (xy < hi), axis=1)
    return inside


def _heights(rng, n: int) -> np.ndarray:
    return np.where(rng.random(n) < 0.5, AGENT_HEIGHT, rng.uniform(0.4, 1.6, n))


def sample_views(scene: Scene, rng: np.random.Generator, views_per_object: int, num_random: int,
                 hfov_deg: float = AGENT_HFOV, tries: int = 24) -> Views:
    """Cameras of one house (module docstring): up to `views_per_object` per object (fewer where
    its room has no free spot in range) then `num_random` looking anywhere."""
    pos, yaw, pitch = [], [], []
    half_fov = math.radians(hfov_deg) / 2
    for obj in scene.objects:
        lo, hi = np.asarray(obj.bbox, np.float64)
        centre = (lo + hi) / 2
        reach = 0.5 * float(np.hypot(*(hi - lo)[:2]))
        for _ in range(views_per_object):
            ang = rng.uniform(-math.pi, math.pi, tries)
            dist = reach + rng.uniform(0.3, 3.0, tries)
            xy = centre[:2] + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
            ok = np.flatnonzero(_free(scene, xy, [r for r in scene.rooms if r.room_id == obj.room_id]))
            if not len(ok):
                continue
            i = ok[0]
            z = _heights(rng, 1)[0]
            pos.append((xy[i, 0], xy[i, 1], z))
            yaw.append(math.atan2(centre[1] - xy[i, 1], centre[0] - xy[i, 0]) + rng.uniform(-0.6, 0.6) * half_fov)
            pitch.append(math.atan2(centre[2] - z, dist[i]) + rng.uniform(-0.25, 0.25))
    x0, y0, x1, y1 = scene.bounds
    while num_random > 0:
        xy = np.stack([rng.uniform(x0, x1, 4 * num_random), rng.uniform(y0, y1, 4 * num_random)], -1)
        xy = xy[_free(scene, xy)][:num_random]
        for p in xy:
            pos.append((p[0], p[1], _heights(rng, 1)[0]))
            yaw.append(rng.uniform(-math.pi, math.pi))
            pitch.append(rng.choice([-math.pi / 6, 0.0, 0.0, math.pi / 6]) + rng.uniform(-0.15, 0.15))
        num_random -= len(xy)
    return Views(np.asarray(pos, np.float32).reshape(-1, 3), np.asarray(yaw, np.float32),
                 np.asarray(pitch, np.float32))


def label_views(prim_object_id: np.ndarray, prim_id: np.ndarray) -> np.ndarray:
    """Label of each view: the object id covering most of the central half of the frame, when it
    covers at least MIN_OBJECT_FRACTION of it; else WALL (structure covers half of it) or ROOM.

    prim_object_id (B, P): object id of each primitive of each view's scene (STRUCTURE = -1);
    prim_id (B, H, W) from render_batch (-1 = floor, ceiling, miss). Returns (B,) int.
    """
    b, h, w = prim_id.shape
    centre = prim_id[:, h // 4:h - h // 4, w // 4:w - w // 4].reshape(b, -1)
    obj = np.where(centre >= 0, np.take_along_axis(prim_object_id, np.maximum(centre, 0), axis=1), ROOM)
    labels = np.empty(b, np.int64)
    for i in range(b):
        ids, counts = np.unique(obj[i], return_counts=True)
        frac = counts / obj.shape[1]
        is_obj = ids >= 0
        if is_obj.any() and frac[is_obj].max() >= MIN_OBJECT_FRACTION:
            labels[i] = ids[is_obj][np.argmax(frac[is_obj])]
        else:
            labels[i] = WALL if frac[ids == STRUCTURE].sum() >= 0.5 else ROOM
    return labels


def _room_of(scene: Scene, xy) -> str:
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
            return room.room_type
    return "room"


def _render(packed, idx, position, yaw, pitch, size: int, hfov_deg: float, chunk: int):
    """render_batch in fixed chunks of `chunk` cameras (the last one padded), so one compiled
    program serves every call: rgb (N, S, S, 3) uint8, prim_id (N, S, S)."""
    n = len(idx)
    chunk = min(chunk, n)
    pad = -n % chunk
    arrays = [np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (idx, position, yaw, pitch)]
    rgbs, prims = [], []
    for s in range(0, n + pad, chunk):
        rgb, _, prim = render_batch(packed, *(a[s:s + chunk] for a in arrays), height=size, width=size,
                                    hfov_deg=hfov_deg, return_ids=True)
        rgbs.append(np.asarray(to_uint8(rgb)))
        prims.append(np.asarray(prim))
    return np.concatenate(rgbs)[:n], np.concatenate(prims)[:n]


class Dataset(NamedTuple):
    """Rendered views and their captions.

    images (N, S, S, 3) uint8; caption_index (N,) row of `captions` for each image;
    captions (K, CAPTIONS_PER_LABEL) str; house (N,) house seed; object_id (N,) the label
    (WALL / ROOM for background views); category, color, material (N,) str ('' for background).
    """

    images: np.ndarray
    caption_index: np.ndarray
    captions: np.ndarray
    house: np.ndarray
    object_id: np.ndarray
    category: np.ndarray
    color: np.ndarray
    material: np.ndarray
    description: np.ndarray  # (N,) the instance's full description (intrinsic + extrinsic), '' for background


def views_per_house(scene: Scene, views_per_object: int) -> int:
    """Upper bound of the views `sample_views` makes in `scene` with RANDOM_VIEW_FRACTION random."""
    return len(scene.objects) * views_per_object + num_random_views(scene, views_per_object)


def num_random_views(scene: Scene, views_per_object: int) -> int:
    n = len(scene.objects) * views_per_object
    return int(round(n * RANDOM_VIEW_FRACTION / (1 - RANDOM_VIEW_FRACTION)))


def make_dataset(house_seeds: list[int], num_images: int, *, seed: int = 0, views_per_object: int = 3,
                 image_size: int = 64, hfov_deg: float = AGENT_HFOV, houses_per_batch: int = 16,
                 random_views: bool = True, render_chunk: int = 512, progress: bool = False) -> Dataset:
    """Render `num_images` labelled views from the houses `house_seeds` (in order, as many houses as
    needed). Raises ValueError before rendering when the seeds are empty or all their houses
    together cannot make `num_images` views."""
    if not house_seeds:
        raise ValueError("make_dataset: no house seeds (an empty house set makes no views)")
    if num_images <= 0:
        raise ValueError(f"make_dataset: num_images = {num_images} must be positive")
    rng = np.random.default_rng(seed)
    scenes = [generate_house(s) for s in house_seeds]
    capacity = [len(s.objects) * views_per_object + (num_random_views(s, views_per_object) if random_views else 0)
                for s in scenes]
    if sum(capacity) < num_images * 1.05:  # rooms without a free spot in range make a few views fewer
        raise ValueError(f"make_dataset: {len(scenes)} houses make at most ~{sum(capacity)} views "
                         f"({views_per_object} per object); {num_images} asked: give more houses")
    budget = -(-max(len(s.primitives) for s in scenes) // 64) * 64  # one compiled renderer for all houses
    bar = None
    if progress:
        import tqdm
        bar = tqdm.tqdm(total=num_images, desc="render views", unit="img")
    out = {k: [] for k in Dataset._fields if k != "captions"}
    captions: list[list[str]] = []
    descriptions: list[str] = []
    made = 0
    for start in range(0, len(scenes), houses_per_batch):
        group = scenes[start:start + houses_per_batch]
        views = [sample_views(s, rng, views_per_object,
                              num_random_views(s, views_per_object) if random_views else 0, hfov_deg) for s in group]
        packed = stack_scenes(group, max_primitives=budget)
        keep = num_images - made  # cameras past the asked number are not rendered
        idx = np.concatenate([np.full(len(v.yaw), i) for i, v in enumerate(views)])[:keep]
        positions = np.concatenate([v.position for v in views])[:keep]
        rgb, prim = _render(packed, idx, positions, np.concatenate([v.yaw for v in views])[:keep],
                            np.concatenate([v.pitch for v in views])[:keep], image_size, hfov_deg, render_chunk)
        labels = label_views(np.asarray(packed.object_id)[idx], prim)
        table: dict[tuple, int] = {}
        for j, (i, lab) in enumerate(zip(idx, labels)):
            scene = group[i]
            if lab >= 0:
                obj = scene.objects[lab]
                key = (i, int(lab))
                facts = (obj.category, obj.color, obj.material)
            else:
                room = _room_of(scene, positions[j])
                key = (i, int(lab), room)
                facts = ("", "", "")
            if key not in table:
                table[key] = len(captions)
                if lab >= 0:
                    text = episodes.describe(scene, obj)
                    descriptions.append(f"{text['intrinsic_attributes']} {text['extrinsic_attributes']}")
                    captions.append(object_captions(scene, obj))
                else:
                    descriptions.append("")
                    captions.append(background_captions(room, lab == WALL))
            out["caption_index"].append(table[key])
            out["description"].append(descriptions[table[key]])
            out["house"].append(scene.seed)
            out["object_id"].append(int(lab))
            out["category"].append(facts[0])
            out["color"].append(facts[1])
            out["material"].append(facts[2])
        out["images"].append(rgb)
        made += len(idx)
        if bar is not None:
            bar.update(len(idx))
        if made >= num_images:
            break
    if bar is not None:
        bar.close()
    if made < num_images:
        raise ValueError(f"make_dataset: the houses made only {made} views, {num_images} asked: give more houses")
    images = np.concatenate(out.pop("images"))[:num_images]
    fields = {k: np.asarray(v)[:num_images] for k, v in out.items()}
    kept, fields["caption_index"] = np.unique(fields["caption_index"], return_inverse=True)
    return Dataset(images=images, captions=np.asarray(captions)[kept], **fields)
