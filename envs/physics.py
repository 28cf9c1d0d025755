"""Agent motion and collision with MuJoCo MJX: one template model serves every house.

Motion is kinematic, as in habitat: MOVE_FORWARD proposes (x, y) + forward_step * (cos yaw,
sin yaw); MJX places the agent there (`mjx.kinematics`) and collides it with the house's
collision proxies (`mjx.collision`); if the agent would come within `agent.clearance` of a proxy
there, or halfway there, the step does not happen (no sliding) and `collided` is True. Turns and
tilts never collide (the agent is vertical and round); pitch saturates at +-pitch_limit.

The MJX collider is a sphere of radius agent.radius + agent.clearance at half the agent's height (see
`envs.mjcf.agent_xml`): against proxies spanning the whole agent band it has exactly the contacts
of the agent's capsule, and mujoco-mjx 3.17's capsule-box test misses contacts near box corners
(the segment lies beside a vertical edge within ~8 deg of a face normal: neither its face nor its
edge branch fires; found by checking against CPU MuJoCo), while its sphere-box test is exact.
MJX reports no gap for separated pairs, only a sentinel, so the clearance is an inflated radius.

One template (`make_template`) holds the agent and K box slots. Each world swaps its own boxes
into the slots (`mjx.Model.tree_replace` of geom_pos / geom_quat / geom_size under vmap), so one
compiled program serves every house. A house has G >= K padded proxies (`WorldGeoms`); when
G > K only the K proxies nearest the proposed position (planar signed distance, a cheap exact
ranking) are fed to MJX, which stays the authority on contact. K = 8 is plenty: a disc of radius
0.18 m cannot touch more than a few wall and furniture boxes at once.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.config import AgentConfig
from envs.geodesic import footprint_boxes, rect_distance
from envs.mjcf import GROUP_PROXY, PROXY_BITS, agent_xml, collision_proxies, load_mjcf, mjcf_document, yaw_quat
from envs.scene import Scene
from envs.timing import timed

ACTION_NAMES = ("STOP", "FORWARD", "LEFT", "RIGHT", "UP", "DOWN")  # habitat's six discrete actions
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN = range(len(ACTION_NAMES))
NUM_ACTIONS = len(ACTION_NAMES)
DEFAULT_SLOTS = 8    # K: proxies fed to MJX per check
_FAR = 1.0e4         # m: padding proxies sit this far away on both x and y
_PAD_SIZE = 0.01     # m: half extent of padding proxies


@flax.struct.dataclass
class WorldGeoms:
    """Collision proxies of one house padded to G, or of S houses stacked (leading (S,)).

    pos (G, 3) box centres (m); quat (G, 4) MuJoCo (w, x, y, z); size (G, 3) half extents (m);
    yaw (G,) rad; num () int32, the real proxies (the rest are tiny boxes _FAR away).
    """

    pos: Any
    quat: Any
    size: Any
    yaw: Any
    num: Any


@flax.struct.dataclass
class AgentPose:
    """xy (..., 2) m; yaw (...) rad in [-pi, pi), from +x towards +y; pitch (...) rad, > 0 up."""

    xy: Any
    yaw: Any
    pitch: Any


def build_world_geoms(scenes: Sequence[Scene], max_geoms: int, agent: AgentConfig = AgentConfig()) -> WorldGeoms:
    """Proxies (`envs.mjcf.collision_proxies`) of each scene padded to `max_geoms`, stacked (S, G, ...).

    Raises ValueError naming the scene whose proxies exceed `max_geoms`.
    """
    s, g = len(scenes), max_geoms
    pos = np.tile(np.array([_FAR, _FAR, agent.height / 2], np.float32), (s, g, 1))
    quat = np.tile(np.array([1, 0, 0, 0], np.float32), (s, g, 1))
    size = np.full((s, g, 3), _PAD_SIZE, np.float32)
    yaw = np.zeros((s, g), np.float32)
    num = np.zeros((s,), np.int32)
    for i, scene in enumerate(scenes):
        proxies = collision_proxies(scene, agent)
        if len(proxies) > g:
            raise ValueError(f"scene {scene.seed} has {len(proxies)} collision proxies, more than max_geoms={g}")
        for j, p in enumerate(proxies):
            pos[i, j], quat[i, j], size[i, j], yaw[i, j] = p.pos, yaw_quat(p.yaw), p.size, p.yaw
        num[i] = len(proxies)
    return WorldGeoms(pos=pos, quat=quat, size=size, yaw=yaw, num=num)


def template_mjcf(num_slots: int, agent: AgentConfig = AgentConfig()) -> str:
    """MJCF of the template: `num_slots` box proxies (`slot_{k}`, geoms 0..K-1) and the agent,
    whose collider is a sphere of radius agent.radius + agent.clearance at half the agent's height."""
    slots = [f'<geom name="slot_{k}" type="box" size="{_PAD_SIZE} {_PAD_SIZE} {_PAD_SIZE}" '
             f'pos="{_FAR} {_FAR} {agent.height / 2}" group="{GROUP_PROXY}" {PROXY_BITS}/>'
             for k in range(num_slots)]
    return mjcf_document(f"template_{num_slots}", slots, agent_xml(agent, "sphere", agent.clearance))


def make_template(num_slots: int = DEFAULT_SLOTS,
                  agent: AgentConfig = AgentConfig()) -> tuple[mujoco.MjModel, mjx.Model]:
    """(mj_model, mjx_model) of `template_mjcf`; close over mjx_model inside jit (as an argument
    of a jitted function it recompiles every call)."""
    if not (isinstance(num_slots, int) and num_slots > 0):
        raise ValueError(f"num_slots = {num_slots!r}: must be a positive integer")
    mj_model = load_mjcf(template_mjcf(num_slots, agent), f"physics template with {num_slots} slots")
    # This process's own device: mjx's default, jax.devices()[0], is process 0's under jax.distributed.
    return mj_model, mjx.put_model(mj_model, device=jax.local_devices()[0])


def proxy_distance(geoms: WorldGeoms, xy: jax.Array) -> jax.Array:
    """Planar signed distance (G,) from point xy (2,) to each proxy rectangle: < 0 inside (m)."""
    d = xy - geoms.pos[:, :2]
    c, s = jnp.cos(geoms.yaw), jnp.sin(geoms.yaw)
    local = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    q = jnp.abs(local) - geoms.size[:, :2]
    return jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def contact_distance(mjx_model: mjx.Model, geoms: WorldGeoms, xy: jax.Array) -> jax.Array:
    """Smallest MJX contact distance (m) between the template's agent collider at xy (2,) and one
    house's proxies (WorldGeoms (G, ...), G >= K slots).

    < 0: the collider penetrates that deep, i.e. the agent comes within agent.clearance of a proxy by
    that much. >= 0: no contact (MJX reports only a sentinel distance then, not the gap).
    """
    k = mjx_model.ngeom - 1
    g = geoms.pos.shape[0]
    if g < k:
        raise ValueError(f"WorldGeoms has {g} proxies per house, fewer than the template's {k} slots")
    pos, quat, size = geoms.pos, geoms.quat, geoms.size
    if g > k:
        _, idx = jax.lax.top_k(-proxy_distance(geoms, xy), k)
        pos, quat, size = pos[idx], quat[idx], size[idx]
    model = mjx_model.tree_replace({
        "geom_pos": mjx_model.geom_pos.at[:k].set(pos),
        "geom_quat": mjx_model.geom_quat.at[:k].set(quat),
        "geom_size": mjx_model.geom_size.at[:k].set(size),
    })
    data = mjx.make_data(model)
    data = data.replace(qpos=jnp.concatenate([xy, jnp.zeros((1,), xy.dtype)]))
    data = mjx.collision(model, mjx.kinematics(model, data))
    return jnp.min(data._impl.contact.dist)  # mjx 3.17 deprecates data.contact for data._impl.contact


def in_collision(mjx_model: mjx.Model, geoms: WorldGeoms, xy: jax.Array) -> jax.Array:
    """True when the agent at xy (2,) would come within agent.clearance of a proxy (MJX contacts)."""
    return contact_distance(mjx_model, geoms, xy) < 0.0


def wrap_angle(angle):
    """Angle(s) into [-pi, pi) rad, for NumPy and JAX arrays alike: the one angle wrap."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def move_agent(mjx_model: mjx.Model, geoms: WorldGeoms, pose: AgentPose, action: jax.Array,
               agent: AgentConfig = AgentConfig()) -> tuple[AgentPose, jax.Array]:
    """Apply one discrete action (STOP .. LOOK_DOWN) to one agent: (new pose, collided).

    MOVE_FORWARD: xy += forward_step * (cos yaw, sin yaw) unless MJX finds contact at the end or
    halfway, then the pose is unchanged and collided is True. The end check alone cannot skip an
    obstacle while forward_step < 2 * radius (checked), but it lets a step cut a proxy's corner (the
    body passed up to 4 cm into furniture, and into pockets the geodesic grid cannot enter); with
    the halfway check the collider's path comes at most r_c - sqrt(r_c^2 - (step / 4)^2) inside
    its clearance (0.011 m for r_c = radius + clearance = 0.19 m, step 0.25 m).
    TURN_LEFT/RIGHT: yaw +-= turn, wrapped to [-pi, pi). LOOK_UP/DOWN: pitch +-= tilt, clipped
    to +-pitch_limit. STOP: nothing.
    Call inside jit with mjx_model closed over; vmap over agents (geoms gathered per agent).
    """
    if agent.forward_step >= 2 * agent.radius:
        raise ValueError(f"agent.forward_step = {agent.forward_step} >= 2 * agent.radius: a step could jump over a "
                         f"thin wall (only the end position is checked)")
    forward = action == MOVE_FORWARD
    heading = jnp.stack([jnp.cos(pose.yaw), jnp.sin(pose.yaw)])
    proposed = pose.xy + agent.forward_step * heading
    checked = jnp.stack([pose.xy + 0.5 * agent.forward_step * heading, proposed])  # halfway, end
    collided = forward & jnp.any(jax.vmap(lambda xy: in_collision(mjx_model, geoms, xy))(checked))
    xy = jnp.where(forward & ~collided, proposed, pose.xy)
    turn = (action == TURN_LEFT).astype(jnp.float32) - (action == TURN_RIGHT).astype(jnp.float32)
    tilt = (action == LOOK_UP).astype(jnp.float32) - (action == LOOK_DOWN).astype(jnp.float32)
    yaw = jnp.where(turn != 0, wrap_angle(pose.yaw + math.radians(agent.turn_deg) * turn), pose.yaw)
    limit = math.radians(agent.pitch_limit_deg)
    pitch = jnp.clip(pose.pitch + math.radians(agent.tilt_deg) * tilt, -limit, limit)
    return AgentPose(xy=xy, yaw=yaw, pitch=pitch), collided


def free_start_poses(scenes: Sequence[Scene], num: int, rng: np.random.Generator,
                     agent: AgentConfig = AgentConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Random collision-free agent positions inside the rooms: (scene index (num,), xy (num, 2)).

    Host-side rejection sampling against the proxies' planar distance (radius + 2 * agent.clearance)."""
    index = rng.integers(0, len(scenes), num)
    xy = np.zeros((num, 2), np.float32)
    for s, scene in enumerate(scenes):
        rows = np.flatnonzero(index == s)
        if len(rows) == 0:  # fewer poses than scenes: this one drew none
            continue
        boxes, _ = footprint_boxes(scene, agent.height)
        rects = np.array([r.rect for r in scene.rooms])
        found = []
        for _ in range(100):
            if len(found) >= len(rows):
                break
            room = rects[rng.integers(0, len(rects), 4 * len(rows) + 16)]
            cand = room[:, :2] + rng.uniform(size=(len(room), 2)) * (room[:, 2:] - room[:, :2])
            clear = rect_distance(cand, boxes).min(-1, initial=np.inf) > agent.radius + 2 * agent.clearance
            found.extend(cand[clear])
        if len(found) < len(rows):
            raise ValueError(f"scene {scene.seed}: found only {len(found)} of {len(rows)} free start positions")
        xy[rows] = np.array(found[:len(rows)])
    return index, xy


def make_rollout(mjx_model: mjx.Model, num_steps: int, agent: AgentConfig = AgentConfig()):
    """A jittable `rollout(world, scene_index (N,), pose, key) -> (poses, actions, collided)`, each
    with leading (T, N), of uniformly random actions; world: stacked WorldGeoms (S, G, ...)."""
    step_all = jax.vmap(lambda g, p, a: move_agent(mjx_model, g, p, a, agent))

    def rollout(world: WorldGeoms, scene_index: jax.Array, pose: AgentPose, key: jax.Array):
        geoms = jax.tree.map(lambda x: x[scene_index], world)

        def body(p, k):
            action = jax.random.randint(k, scene_index.shape, 0, NUM_ACTIONS)
            p, collided = step_all(geoms, p, action)
            return p, (p, action, collided)

        _, out = jax.lax.scan(body, pose, jax.random.split(key, num_steps))
        return out

    return rollout


def physics_bench(num_envs: int = 256, num_steps: int = 100, seeds: Sequence[int] = (0, 1, 2, 3),
                  num_slots: int | None = DEFAULT_SLOTS, repeats: int = 3,
                  house_options: dict | None = None) -> dict[str, float]:
    """Figure (a), motion and collision alone: `num_envs` agents taking random actions in
    `generate_house(seed, **house_options)` houses, one jitted scan of `num_steps`.

    num_slots: proxies fed to MJX per check (None: all of the house's, no culling).
    Returns and prints compile seconds and world-steps per second (best of `repeats`).
    """
    from envs.scene import generate_house  # the generator is only needed here

    scenes = [generate_house(seed, **(house_options or {})) for seed in seeds]
    max_geoms = max(len(collision_proxies(s)) for s in scenes)
    slots = max_geoms if num_slots is None else num_slots
    world = build_world_geoms(scenes, max(max_geoms, slots))
    _, mjx_model = make_template(slots)
    index, xy = free_start_poses(scenes, num_envs, np.random.default_rng(0))
    pose = AgentPose(xy=jnp.asarray(xy), yaw=jnp.zeros(num_envs), pitch=jnp.zeros(num_envs))
    run = jax.jit(make_rollout(mjx_model, num_steps))
    args = (jax.device_put(world), jnp.asarray(index), pose)
    keys = iter(jax.random.split(jax.random.key(1), repeats + 1))  # a fresh key per call
    t = timed(lambda: run(*args, next(keys)), repeats)
    compile_s, best = t.first_s, t.best_s
    figures = {"num_envs": num_envs, "num_steps": num_steps, "proxies_per_house": max_geoms, "slots": slots,
               "compile_s": compile_s, "world_steps_per_s": num_envs * num_steps / best}
    print(f"physics [{jax.devices()[0].platform}] envs={num_envs} steps={num_steps} proxies<={max_geoms} "
          f"slots={slots}: compile {compile_s:.1f} s, {figures['world_steps_per_s']:,.0f} world-steps/s")
    return figures


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Figure (a): MJX motion and collision alone.")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--slots", type=int, nargs="+", default=[DEFAULT_SLOTS, 0], help="0: no culling")
    args = parser.parse_args()
    for k in args.slots:
        physics_bench(args.num_envs, args.steps, num_slots=k or None)
