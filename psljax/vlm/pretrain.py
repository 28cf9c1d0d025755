"""Contrastive pretraining of the world VLM on rendered training-split houses.

    python -m psljax.vlm.pretrain --houses 400 --images 40000 --steps 3000 --out runs/vlm/world-small.npz

Renders the dataset once (psljax.vlm.data; cached as .npz under --cache-dir, keyed by the data
arguments), tokenizes every caption, then trains with the symmetric InfoNCE loss of CLIP:
    L = (CE(s * I T^T, Y) + CE(s * T I^T, Y^T)) / 2,
I, T the L2-normalised image / text embeddings of a batch, s = exp(logit_scale) (learned, <= 100),
Y the target distribution: row i spreads evenly over the batch captions whose tokens equal
caption i's (identical captions of different images are positives, not negatives).
Each step draws `batch` images uniformly and one of each image's captions; images are flipped
left-right at random, and a fraction --lowres of them is seen at half resolution. Writes the checkpoint (float16, psljax.vlm.model format) and a card .json
beside it (config, sha256, command, data and training figures). Reproducible from --seed.
"""
import argparse
import hashlib
import json
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs.scene import house_seeds
from psljax.clip.load import encode_image, encode_text, tokenize
from psljax.vlm import data as vdata
from psljax.vlm.model import VLMConfig, init_params, make_bundle, save_checkpoint

MAX_LOGIT_SCALE = float(np.log(100.0))


def clip_loss(image_emb, text_emb, logit_scale, same):
    """Symmetric InfoNCE (module docstring). image_emb, text_emb (B, D) unnormalised; logit_scale ()
    log scale; same (B, B) bool, caption i == caption j. Returns (loss, image->text top-1 accuracy)."""
    i = image_emb / jnp.linalg.norm(image_emb, axis=-1, keepdims=True)
    t = text_emb / jnp.linalg.norm(text_emb, axis=-1, keepdims=True)
    logits = jnp.exp(logit_scale) * i @ t.T
    target = same / same.sum(axis=1, keepdims=True)
    loss = 0.5 * (optax.softmax_cross_entropy(logits, target).mean()
                  + optax.softmax_cross_entropy(logits.T, target.T).mean())
    acc = jnp.take_along_axis(same, jnp.argmax(logits, axis=1)[:, None], axis=1).mean()
    return loss, acc


def tokenize_captions(captions: np.ndarray, bundle) -> np.ndarray:
    """(K, M) caption strings -> (K, M, context_length) int32 tokens (unique strings tokenized once)."""
    unique, inverse = np.unique(captions.reshape(-1), return_inverse=True)
    return tokenize(list(unique), bundle)[inverse].reshape(*captions.shape, -1)


def make_train_chunk(bundle, optimizer, tokens, images, caption_index, batch: int, steps: int, lowres: float = 0.0):
    """A jitted `(params, opt_state, key) -> (params, opt_state, key, loss (steps,), acc (steps,))`
    running `steps` optimizer steps in a scan over batches drawn on device from `images` (N, S, S, 3)
    uint8, `caption_index` (N,) and the caption `tokens` (K, M, L). A fraction `lowres` of the
    images is 2x2-averaged and upsampled back (bilinear), as frames of a half-size camera reach
    the tower through `preprocess`."""
    n, m = images.shape[0], tokens.shape[1]

    def loss_fn(params, key):
        k_img, k_cap, k_flip, k_low = jax.random.split(key, 4)
        idx = jax.random.randint(k_img, (batch,), 0, n)
        tok = tokens[caption_index[idx], jax.random.randint(k_cap, (batch,), 0, m)]
        rgb = images[idx].astype(jnp.float32) / 255.0
        rgb = jnp.where(jax.random.bernoulli(k_flip, 0.5, (batch, 1, 1, 1)), rgb[:, :, ::-1], rgb)
        if lowres > 0:  # the frame as a half-size camera would see it, upsampled as preprocess does
            b, h, w, c = rgb.shape
            half = rgb.reshape(b, h // 2, 2, w // 2, 2, c).mean(axis=(2, 4))
            up = jax.image.resize(half, rgb.shape, method="bilinear")
            rgb = jnp.where(jax.random.bernoulli(k_low, lowres, (batch, 1, 1, 1)), up, rgb)
        same = jnp.all(tok[:, None] == tok[None], axis=-1)
        return clip_loss(encode_image(bundle, params["image"], rgb), encode_text(bundle, params["text"], tok),
                         params["logit_scale"], same)

    def step(carry, _):
        params, opt_state, key = carry
        key, sub = jax.random.split(key)
        (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, sub)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        params["logit_scale"] = jnp.clip(params["logit_scale"], 0.0, MAX_LOGIT_SCALE)
        return (params, opt_state, key), (loss, acc)

    @jax.jit
    def chunk(params, opt_state, key):
        (params, opt_state, key), (loss, acc) = jax.lax.scan(step, (params, opt_state, key), None, length=steps)
        return params, opt_state, key, loss, acc

    return chunk


def _dataset(args) -> vdata.Dataset:
    """The rendered dataset of the data arguments, from the cache when it holds it."""
    keys = dict(houses=args.houses, offset=args.offset, images=args.images, seed=args.seed,
                views_per_object=args.views_per_object, image_size=args.image_size, hfov=args.hfov)
    digest = hashlib.sha256(json.dumps(keys, sort_keys=True).encode()).hexdigest()[:12]
    path = os.path.join(args.cache_dir, f"views-{digest}.npz") if args.cache_dir else None
    if path and os.path.isfile(path):
        with np.load(path, allow_pickle=False) as z:
            return vdata.Dataset(**{k: z[k] for k in vdata.Dataset._fields})
    ds = vdata.make_dataset(house_seeds("train", args.houses, args.offset), args.images, seed=args.seed,
                            views_per_object=args.views_per_object, image_size=args.image_size,
                            hfov_deg=args.hfov, progress=True)
    if path:
        os.makedirs(args.cache_dir, exist_ok=True)
        np.savez(path, **ds._asdict())
    return ds


def check_args(args) -> None:
    """Errors that need no rendering or compilation."""
    if args.houses <= 0:
        raise ValueError(f"--houses {args.houses}: pretraining needs at least one training house")
    if args.batch > args.images:
        raise ValueError(f"--batch {args.batch} is larger than the dataset (--images {args.images})")
    if args.steps <= 0 or args.batch <= 1:
        raise ValueError(f"--steps {args.steps} and --batch {args.batch} must be positive (batch >= 2)")
    if args.image_size < 16:
        raise ValueError(f"--image-size {args.image_size}: the image tower needs at least 16 px")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m psljax.vlm.pretrain", description=__doc__.split("\n\n")[0])
    p.add_argument("--houses", type=int, default=400, help="training-split houses (house_seeds('train', n))")
    p.add_argument("--offset", type=int, default=0, help="first training house")
    p.add_argument("--images", type=int, default=40000, help="rendered views in the dataset")
    p.add_argument("--views-per-object", type=int, default=3)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--hfov", type=float, default=vdata.AGENT_HFOV)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--lowres", type=float, default=0.0,
                   help="fraction of images seen at half resolution (upsampled), for 32 px cameras")
    p.add_argument("--steps-per-call", type=int, default=50, help="optimizer steps per jitted scan")
    p.add_argument("--embed-dim", type=int, default=VLMConfig.embed_dim)
    p.add_argument("--image-width", type=int, default=VLMConfig.image_width)
    p.add_argument("--text-width", type=int, default=VLMConfig.text_width)
    p.add_argument("--text-layers", type=int, default=VLMConfig.text_layers)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default="data/vlm", help="where rendered datasets are cached ('' = no cache)")
    p.add_argument("--out", default="runs/vlm/world-small.npz")
    return p.parse_args(argv)


def pretrain(args) -> dict:
    """Render (or load) the dataset, train, write the checkpoint and its card; returns the card."""
    check_args(args)
    config = VLMConfig(embed_dim=args.embed_dim, image_size=args.image_size, image_width=args.image_width,
                       text_width=args.text_width, text_layers=args.text_layers)
    t0 = time.time()
    ds = _dataset(args)
    render_s = time.time() - t0
    key = jax.random.key(args.seed)
    key, k_init = jax.random.split(key)
    params = init_params(config, k_init)
    bundle = make_bundle(config, params, "psljax/world-small/training")
    tokens = tokenize_captions(ds.captions, bundle)
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.lr, max(1, args.steps // 20), args.steps)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=args.weight_decay))
    opt_state = optimizer.init(params)
    per_call = min(args.steps_per_call, args.steps)
    chunk = make_train_chunk(bundle, optimizer, jnp.asarray(tokens), jnp.asarray(ds.images),
                             jnp.asarray(ds.caption_index), args.batch, per_call, args.lowres)
    import tqdm

    losses, accs = [], []
    t1 = time.time()
    with tqdm.tqdm(total=args.steps, desc="pretrain", unit="step") as bar:
        for _ in range(-(-args.steps // per_call)):
            params, opt_state, key, loss, acc = chunk(params, opt_state, key)
            losses.append(np.asarray(loss))
            accs.append(np.asarray(acc))
            bar.update(per_call)
            bar.set_postfix(loss=f"{losses[-1].mean():.3f}", acc=f"{accs[-1].mean():.3f}",
                            scale=f"{float(np.exp(params['logit_scale'])):.1f}")
    train_s = time.time() - t1
    steps = per_call * len(losses)
    # Tokens no caption uses never got a gradient: zero their rows so that the file compresses.
    used = np.zeros(config.vocab_size, bool)
    used[np.unique(tokens)] = True
    emb = params["text"]["token_embedding"]["embedding"]
    params["text"]["token_embedding"]["embedding"] = jnp.where(jnp.asarray(used)[:, None], emb, 0.0)
    digest = save_checkpoint(args.out, config, params)
    card = {
        "name": "psljax/world-small", "config": json.loads(config.to_json()), "sha256": digest,
        "weights": os.path.basename(args.out), "dtype": "float16",
        "command": "python -m psljax.vlm.pretrain " + shlex.join(sys.argv[1:]) if __name__ == "__main__" else "",
        "data": {"split": "train", "houses": args.houses, "offset": args.offset, "images": int(len(ds.images)),
                 "object_views": int((ds.object_id >= 0).sum()), "labels": int(len(ds.captions)),
                 "captions": int(len(np.unique(ds.captions))), "views_per_object": args.views_per_object,
                 "hfov_deg": args.hfov, "image_size": args.image_size, "seed": args.seed,
                 "tokens_used": int(used.sum())},
        "training": {"steps": steps, "batch": args.batch, "lr": args.lr, "weight_decay": args.weight_decay, "lowres": args.lowres,
                     "final_loss": float(np.concatenate(losses)[-per_call:].mean()),
                     "final_batch_accuracy": float(np.concatenate(accs)[-per_call:].mean()),
                     "logit_scale": float(np.exp(params["logit_scale"])), "render_s": round(render_s, 1),
                     "train_s": round(train_s, 1), "device": str(jax.devices()[0].device_kind),
                     "parameters": int(sum(x.size for x in jax.tree.leaves(params)))},
    }
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump(card, f, indent=1, sort_keys=True)
    return card


def main(argv=None) -> None:
    card = pretrain(parse_args(argv))
    print(json.dumps({k: card[k] for k in ("sha256", "data", "training")}, indent=1))


if __name__ == "__main__":
    main()
