"""Evaluation videos: per episode, the agent's RGB view beside its goal (image or text) and a
top-down map of the house (walls and furniture, goal objects, viewpoints or goal position, start,
the path so far), with the outcome in the title. mp4 through imageio-ffmpeg, GIF where ffmpeg is
missing. Frames come from re-rendering the recorded poses (`EvalResult.trajectory`) with the
renderer the agent saw, so videos cost nothing during the jitted evaluation.
"""
from __future__ import annotations

import os

import numpy as np

from envs import geodesic, render
from envs.episodes import goal_points
from envs.physics import ACTION_NAMES
from psljax.tasks import TASKS

FPS = 4
FRAME_PX = (768, 256)  # width, height of a video frame (multiples of 16 for H.264)


def agent_views(prep, trajectory: dict, e: int, steps: int) -> np.ndarray:
    """The agent's RGB frames (steps + 1, H, W, 3) uint8 at its recorded poses."""
    cam, agent = prep.settings.camera, prep.settings.agent
    xy = trajectory["xy"][:, e]  # every recorded pose: one render shape for all episodes
    house = np.full(len(xy), int(prep.dataset.source.episodes.house[e]), np.int32)
    position = np.concatenate([xy, np.full((len(xy), 1), agent.camera_height, np.float32)], -1)
    rgb, _ = render.render_batch(prep.dataset.houses.packed, house, position, trajectory["yaw"][:, e],
                                 trajectory["pitch"][:, e], height=cam.height, width=cam.width,
                                 hfov_deg=cam.hfov_deg, max_depth=cam.max_depth)
    return np.asarray(render.to_uint8(rgb[:steps + 1]))


def goal_panel(prep, e: int):
    """What the agent was asked for: an image (H, W, 3) in [0, 1] or a text (str)."""
    ep = prep.episodes[e]
    if TASKS[prep.task][1] == "text":
        if "attribute_data" in ep:
            a = ep["attribute_data"]
            return f"{a['intrinsic_attributes']}\n{a['extrinsic_attributes']}"
        return f"Find a {ep['object_category'].replace('_', ' ')}"
    ev = prep.dataset.source.episodes
    scene = prep.scenes[int(ev.house[e])]
    rgb, _ = render.render(scene, np.asarray(ev.camera_position[e]),
                           float(ev.camera_yaw[e]), float(ev.camera_pitch[e]), height=128, width=128,
                           hfov_deg=float(ev.camera_hfov_deg[e]))
    return np.asarray(rgb)


def _wrap_text(text: str, width: int = 28) -> str:
    import textwrap
    return "\n".join(textwrap.fill(line, width) for line in text.split("\n"))


def episode_frames(prep, trajectory: dict, metrics: dict, e: int) -> list[np.ndarray]:
    """Video frames (FRAME_PX[1], FRAME_PX[0], 3) uint8 of episode e, one per pose."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.patches as patches
    import matplotlib.pyplot as plt

    steps = int(metrics["num_steps"][e])
    views = agent_views(prep, trajectory, e, steps)
    ep = prep.episodes[e]
    scene = prep.scenes[int(prep.dataset.source.episodes.house[e])]
    grid = geodesic.occupancy_grid(scene, inflate=0.02)  # > 0: a cell inside a wall counts as blocked
    free = np.asarray(grid.free)
    h, w = free.shape
    ox, oy = np.asarray(grid.origin)
    extent = (ox - grid.cell / 2, ox + (w - 0.5) * grid.cell, oy - grid.cell / 2, oy + (h - 0.5) * grid.cell)

    fig = plt.figure(figsize=(FRAME_PX[0] / 64, FRAME_PX[1] / 64), dpi=64)
    ax_view, ax_goal, ax_map = (fig.add_axes([0.01 + i / 3, 0.02, 0.31, 0.8]) for i in range(3))
    for ax in (ax_view, ax_goal, ax_map):
        ax.set_xticks([])
        ax.set_yticks([])
    image = ax_view.imshow(views[0], interpolation="nearest")
    ax_view.set_title("agent view", fontsize=9)
    goal = goal_panel(prep, e)
    if isinstance(goal, str):
        ax_goal.text(0.5, 0.5, _wrap_text(goal), ha="center", va="center", fontsize=9, wrap=True)
    else:
        ax_goal.imshow(goal)
    ax_goal.set_title("goal", fontsize=9)
    ax_map.imshow(np.where(free, 0.95, 0.25)[..., None].repeat(3, -1), origin="lower", extent=extent)
    goal_ids = {g.get("object_id") for g in ep["goals"]}
    for obj in scene.objects:
        box = geodesic.object_footprint(obj)
        if box is None:
            continue
        cx, cy, hx, hy, yaw = box
        mine = obj.object_id in goal_ids and "object_id" in ep["goals"][0]
        ax_map.add_patch(patches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, angle=np.degrees(yaw),
                                           rotation_point="center", fill=mine, alpha=0.8,
                                           color="tab:orange" if mine else "tab:blue", lw=0.6))
    pts = goal_points(ep)
    ax_map.plot(pts[:, 0], pts[:, 1], ".", color="tab:green", ms=2, label="goal / viewpoints")
    xy = trajectory["xy"][:steps + 1, e]
    ax_map.plot(xy[0, 0], xy[0, 1], "o", color="tab:purple", ms=5, label="start")
    path, = ax_map.plot([], [], "-", color="tab:red", lw=1.2)
    head, = ax_map.plot([], [], "^", color="tab:red", ms=5)
    ax_map.set_xlim(extent[0], extent[1])
    ax_map.set_ylim(extent[2], extent[3])
    ax_map.set_title("top-down map", fontsize=9)
    outcome = (f"{'SUCCESS' if metrics['success'][e] > 0 else 'failure'}  SPL {metrics['spl'][e]:.2f}  "
               f"d_T {metrics['distance_to_goal'][e]:.2f} m")
    frames = []
    for t in range(steps + 1):
        image.set_data(views[t])
        path.set_data(xy[:t + 1, 0], xy[:t + 1, 1])
        head.set_data(xy[t:t + 1, 0], xy[t:t + 1, 1])
        act = ACTION_NAMES[int(trajectory["action"][t - 1, e])] if t else "start"
        fig.suptitle(f"{prep.task} episode {ep['episode_id']}  step {t}/{steps} ({act})  |  {outcome}", fontsize=10)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return frames


def write_video(path_stem: str, frames: list[np.ndarray], fps: int = FPS) -> str:
    """Write frames as path_stem.mp4 (libx264), or path_stem.gif when ffmpeg is unavailable."""
    import imageio.v2 as imageio
    try:
        import imageio_ffmpeg  # noqa: F401
        path = path_stem + ".mp4"
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=16, quality=7) as writer:
            for f in frames:
                writer.append_data(f)
    except (ImportError, RuntimeError, OSError):
        path = path_stem + ".gif"
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    return path


def write_videos(prep, result, k: int, out_dir: str) -> list[str]:
    """Videos of the first k episodes of an EvalResult under out_dir; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for e in range(k):
        frames = episode_frames(prep, result.trajectory, result.metrics, e)
        paths.append(write_video(os.path.join(out_dir, f"episode-{prep.episodes[e]['episode_id']}"), frames))
    return paths
