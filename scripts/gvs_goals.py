"""Rewrite an ImageNav dataset so that each goal image is the view a run's training store would
keep at that goal point: the lowest-entropy view (paper Eq. 1) among the run's candidate views
(store.num_yaws yaws at each of store.pitches_deg, around the store's random base yaw), rendered
at the store's HFOV and height. Starts, goal points and the success test stay the episode's own.

habitat's ImageNav protocol (and our val datasets) takes the goal image at a random yaw and pitch 0;
PSL trains on GVS views. Evaluating one checkpoint on both files tells how much of the gap between
training and val success comes from goal views unlike the training ones, not from new places.

  python scripts/gvs_goals.py RUN --episodes IN.json.gz --out OUT.json.gz
"""
import argparse
import dataclasses
import gzip
import json
import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs.cli import cli  # noqa: E402


def gvs_goal_views(config, clip, scenes, episodes):
    """([(yaw, pitch) radians of the lowest-entropy candidate view at each episode's goal point],
    [(its Eq. 1 entropy, the entropy of the episode's own goal view at the store's HFOV)], store
    settings), in episode order; scenes: the episodes' houses (`envs.episodes.dataset_scenes`)."""
    import jax.numpy as jnp
    import numpy as np

    from psljax import experiment
    from psljax import goal_store as gs
    from psljax.text_queries import clip_text_encoder, object_text_query
    settings = dataclasses.replace(experiment.store_settings(config, clip), gvs=True, num_keep=1)
    text_emb = object_text_query(clip_text_encoder(clip), settings.categories, settings.template)
    embed = gs.make_view_embedder(clip, settings)
    by_seed = {s.seed: s for s in scenes}
    views, entropy = [None] * len(episodes), [None] * len(episodes)
    for seed in dict.fromkeys(ep["scene_id"] for ep in episodes):
        idx = [i for i, ep in enumerate(episodes) if ep["scene_id"] == seed]
        goals = [episodes[i]["goals"][0] for i in idx]
        xy = np.array([g["position"][:2] for g in goals], np.float32)
        store = gs.build_house_store(by_seed[seed], xy, embed, text_emb, settings)
        own = gs.view_entropy(embed(gs.pack_house(by_seed[seed]),
                                    jnp.asarray([[*g["position"][:2], g["camera_height"]] for g in goals], jnp.float32),
                                    jnp.asarray([g["yaw"] for g in goals], jnp.float32),
                                    jnp.asarray([g["pitch"] for g in goals], jnp.float32)), text_emb, settings.temperature)
        for j, i in enumerate(idx):
            views[i] = (float(store.yaw[0, j, 0]), float(store.pitch[0, j, 0]))
            entropy[i] = (float(store.entropy[0, j, 0]), float(own[j]))
    return views, entropy, settings


@cli
def main(argv=None):
    import numpy as np

    from envs import episodes as episodes_lib
    from psljax import experiment, policy
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run folder: its CLIP and store settings pick the views")
    p.add_argument("--episodes", required=True, help="ImageNav dataset (.json.gz), scenes/ beside it")
    p.add_argument("--out", required=True, help="the rewritten dataset; scenes/ is copied beside it")
    args = p.parse_args(argv)
    with gzip.open(args.episodes, "rt", encoding="utf-8") as f:
        data = json.load(f)
    if data.get("task") != "imagenav":
        raise ValueError(f"{args.episodes}: task {data.get('task')!r}, gvs_goals rewrites ImageNav datasets only")
    episodes = episodes_lib.load_episodes(args.episodes)
    config = policy.run_config(args.run)
    clip = experiment.load_vlm(config)
    views, entropy, settings = gvs_goal_views(config, clip, episodes_lib.dataset_scenes(args.episodes, episodes), episodes)
    for ep, (yaw, pitch) in zip(data["episodes"], views):
        ep["goals"][0].update(yaw=yaw, pitch=pitch, rotation=episodes_lib.yaw_quaternion(yaw),
                              hfov_deg=settings.hfov_deg, camera_height=settings.camera_height)
    episodes_lib.write_dataset(args.out, data)
    src = os.path.join(os.path.dirname(os.path.abspath(args.episodes)), "scenes")
    if os.path.isdir(src):
        shutil.copytree(src, os.path.join(os.path.dirname(os.path.abspath(args.out)), "scenes"), dirs_exist_ok=True)
    pitch = [round(float(np.degrees(v[1]))) for v in views]
    print(f"{len(views)} goals rewritten to GVS views -> {args.out}")
    print("pitch (deg): " + ", ".join(f"{p}: {pitch.count(p)}" for p in sorted(set(pitch))))
    print(f"mean Eq. 1 entropy: the dataset's own goal views {np.mean([e[1] for e in entropy]):.3f}, "
          f"the GVS views {np.mean([e[0] for e in entropy]):.3f}")


if __name__ == "__main__":
    main()
