"""Goal embeddings of evaluation episodes (paper Sec. 4.3 and 5): image goals rendered at each
episode's goal camera and embedded with the run's frozen CLIP image tower; text goals (ObjectNav
category prompts, InstanceNav descriptions) embedded with its text tower and turned into a goal by
the goal mode, 'sei' semantic expansion over the run's support bank (Eq. 3), 'text' the raw text
embedding, 'nearest' the nearest bank member. All L2-normalised, like training's goal views.
"""
from __future__ import annotations

import jax
import numpy as np

from envs import episodes as episodes_lib
from envs import render
from envs.cli import cli
from envs.scene import Scene, stack_scenes
from psljax.clip import l2_normalize
from psljax.policy import RunPolicy
from psljax.tasks import TASKS


def goal_images(scenes: list[Scene], ev: episodes_lib.EvalEpisodes, size: int, batch: int = 16) -> np.ndarray:
    """Goal images (E, size, size, 3) float32 in [0, 1] of every episode's goal camera, rendered in
    batches of one HFOV (the renderer compiles once per HFOV)."""
    packed = stack_scenes(scenes)
    hfov = np.asarray(ev.camera_hfov_deg)
    e = len(hfov)
    out = np.zeros((e, size, size, 3), np.float32)
    for h in np.unique(hfov):
        rows = np.flatnonzero(hfov == h)
        for i in range(0, len(rows), batch):
            r = rows[i:i + batch]
            pad = np.concatenate([r, np.full(batch - len(r), r[-1])])  # one shape per HFOV
            rgb, _ = render.render_batch(packed, ev.house[pad], ev.camera_position[pad], ev.camera_yaw[pad],
                                         ev.camera_pitch[pad], height=size, width=size, hfov_deg=float(h))
            out[r] = np.asarray(rgb)[:len(r)]
    return out


def support_bank_file(run_dir: str, path: str | None = None) -> str | None:
    """The bank file text goals read: `path` when given, else support_bank.npz in the run folder
    when training saved one; None when neither is there (`support_bank` then uses the store)."""
    import os

    from psljax import support_bank as sb
    own = os.path.join(run_dir, sb.SUPPORT_BANK_FILE)
    return path or (own if os.path.exists(own) else None)


def support_bank(run: RunPolicy, cache_dir: str = ".cache", path: str | None = None):
    """The support bank text goals retrieve from: `support_bank_file` (the bank file `path`, one of
    `bank_variant`'s, or the run's own), else the bank of the run's goal-view store (the goal views
    training showed, `support_bank_from_store`, lambda 0.8)."""
    from psljax import experiment
    from psljax import support_bank as sb
    path = support_bank_file(run.run_dir, path)
    if path:
        return sb.load_support_bank(path, clip_id=run.clip.model_id)
    store = experiment.world(run.config, cache_dir, run.clip)[-1]
    views = int(np.prod(store.embeddings.shape[:-1]))
    return sb.support_bank_from_store(store, capacity=min(sb.DEFAULT_CAPACITY, views))


def bank_variant(run: RunPolicy, *, size: int | None = None, seed: int = 0, threshold: float = 1.0,
                 instances: str | None = None, store: str | None = None, cache_dir: str = ".cache"):
    """The support banks of the paper's bank ablations, as a SupportBank:
    - Supp. Fig. VI: `size` goal views drawn at random (seed) from the run's goal-view store, or from
      the store file `store` (made with the run's CLIP; for banks larger than the run's own store),
      offered through lambda = `threshold` (1.0: no filter; only exact repeats are dropped);
    - Table 5's IIN support set: the goal images of the InstanceNav-image dataset `instances`
      (rendered at their goal cameras, embedded like image goals), through lambda = `threshold`."""
    from psljax import experiment
    from psljax import goal_store
    from psljax import support_bank as sb
    if instances and store:
        raise ValueError("give --instances or --store as the bank's source, not both")
    if instances:
        eps = episodes_lib.load_episodes(instances)
        scenes = episodes_lib.dataset_scenes(instances, eps)
        emb = goal_embeddings(run, "instancenav_image", "image", eps, scenes,
                              episodes_lib.build_eval_episodes(eps, scenes), cache_dir)
    else:
        views = (goal_store.load_goal_store(store, clip_id=run.clip.model_id) if store
                 else experiment.world(run.config, cache_dir, run.clip)[-1])
        emb = np.asarray(views.embeddings, np.float32).reshape(-1, views.embeddings.shape[-1])
    if size is not None:
        if not 0 < size <= len(emb):
            raise ValueError(f"--size {size}: the source holds {len(emb)} embeddings")
        emb = emb[np.random.default_rng(seed).permutation(len(emb))[:size]]
    return sb.build_support_bank(emb, threshold=threshold, capacity=len(emb), clip_id=run.clip.model_id)


def text_queries(run: RunPolicy, task: str, eps: list[dict], object_template: str | None = None) -> np.ndarray:
    """(E, D) CLIP text queries z_T: ObjectNav prompts of the category (`object_template`, default
    the bare name), InstanceNav (intrinsic bindings + extrinsic) / 2 (`psljax.text_queries`)."""
    from psljax import text_queries as tq
    encode = tq.clip_text_encoder(run.clip)
    if TASKS[task][0] == "objectnav":
        cats = sorted({ep["object_category"] for ep in eps})
        table = dict(zip(cats, tq.object_text_query(encode, cats, object_template or tq.DEFAULT_OBJECT_TEMPLATE)))
        return np.stack([table[ep["object_category"]] for ep in eps])
    return np.stack([tq.instance_text_query(encode, ep["attribute_data"]["intrinsic_attributes"],
                                            ep["attribute_data"]["extrinsic_attributes"]) for ep in eps])


def goal_embeddings(run: RunPolicy, task: str, goal_mode: str, eps: list[dict], scenes: list[Scene],
                    ev: episodes_lib.EvalEpisodes, cache_dir: str = ".cache",
                    object_template: str | None = None, bank_path: str | None = None) -> np.ndarray:
    """(E, D) L2-normalised goal embeddings of the episodes (module docstring)."""
    from psljax import experiment
    from psljax import support_bank as sb
    from psljax.clip import encode_image
    if TASKS[task][1] == "image":
        images = goal_images(scenes, ev, int(run.config.store.image_size))
        embed = jax.jit(lambda p, x: encode_image(run.clip, p, x))
        z = np.concatenate([np.asarray(embed(run.clip.params["image"], images[i:i + 64]))
                            for i in range(0, len(images), 64)])
        return np.asarray(l2_normalize(z))
    query = text_queries(run, task, eps, object_template)
    if goal_mode == "text":
        return np.asarray(l2_normalize(query))
    temperature = experiment.store_settings(run.config, run.clip).temperature
    bank = support_bank(run, cache_dir, bank_path)
    return np.asarray(sb.retrieve_goal(bank, query, temperature, nearest=goal_mode == "nearest"))


@cli
def main(argv=None):
    """`python -m psljax.goals bank ...`: write a bank of `bank_variant` for `eval.py --support-bank`."""
    import argparse
    import sys

    from psljax import support_bank as sb
    from psljax.policy import load_policy
    p = argparse.ArgumentParser(prog="python -m psljax.goals", description="support banks of the bank ablations")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bank", help="write a support bank file for eval.py --support-bank")
    b.add_argument("--run", required=True, help="run folder (its CLIP, and its goal-view store for --size)")
    b.add_argument("--size", type=int, default=None, help="embeddings drawn at random (from the run's store, "
                   "from --store, or from --instances)")
    b.add_argument("--store", default=None, help="goal-view store .npz to draw from instead of the run's "
                   "(made with the run's CLIP)")
    b.add_argument("--seed", type=int, default=0, help="seed of the random draw")
    b.add_argument("--instances", default=None, help="InstanceNav-image dataset whose goal images form the bank")
    b.add_argument("--threshold", type=float, default=1.0, help="lambda; 1.0 keeps all but exact repeats, "
                   f"{sb.PAPER_THRESHOLD} is training's filter")
    b.add_argument("--cache-dir", default=".cache")
    b.add_argument("--out", required=True, help="bank .npz to write")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.size is None and args.instances is None and args.store is None:
        p.error("give --size (a random subset of the run's goal views), --store (another store's views), "
                "--instances (an IIN bank), or --size with either")
    bank = bank_variant(load_policy(args.run), size=args.size, seed=args.seed, threshold=args.threshold,
                        instances=args.instances, store=args.store, cache_dir=args.cache_dir)
    sb.save_support_bank(bank, args.out)
    print(f"{args.out}: {int(bank.count)} members (lambda {args.threshold})")
    return args.out


if __name__ == "__main__":
    main()
