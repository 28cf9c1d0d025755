"""Zero-shot figures of a VLM on held-out (test-split) houses.

    python -m psljax.vlm.report [--houses 24 --images 1500] [--model psljax/world-small] [--card]

Views come from psljax.vlm.data (object views only, labelled by the dominant object). Figures:
top-1 accuracy of the category (among all envs.scene.OBJECT_CATEGORIES, prompt "a photo of a
{category}"), the colour (among COLOR_NAMES, "a {color} object"; windows excluded, descriptions
name them without colour) and the material (among MATERIALS, "a {material} object"), and
image-to-text recall@1/5 over the distinct instance descriptions (intrinsic + extrinsic,
envs.episodes.describe) of the views' houses, each view ranked against its own house's, and the
modality gap between the views and their categories' ObjectNav prompts (`modality_gap`). The same
figures for a random-weight model of the same config give the floor.
"""
import argparse
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from envs.scene import COLOR_NAMES, MATERIALS, OBJECT_CATEGORIES, house_seeds
from psljax.clip.load import encode_image, encode_text, load_clip, tokenize
from psljax.text_queries import object_prompt
from psljax.vlm import data as vdata


def _normed(x):
    return x / jnp.linalg.norm(x, axis=-1, keepdims=True)


@functools.partial(jax.jit, static_argnums=0)  # keyed by the tower's config: models of one config share it
def _embed_images(module, params, images):
    return _normed(encode_image(module, params, images.astype(jnp.float32) / 255.0))


def _text(bundle, texts) -> np.ndarray:
    return np.asarray(_normed(encode_text(bundle, bundle.params["text"], jnp.asarray(tokenize(texts, bundle)))))


def image_embeddings(bundle, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """(N, S, S, 3) uint8 -> (N, D) L2-normalised image embeddings (the last batch padded)."""
    pad = -len(images) % batch if len(images) > batch else 0
    images = np.concatenate([images, np.zeros((pad,) + images.shape[1:], images.dtype)])
    out = [np.asarray(_embed_images(bundle.image_module, bundle.params["image"], images[s:s + batch]))
           for s in range(0, len(images), batch)]
    return np.concatenate(out)[:len(images) - pad]


def _top1(emb, names, truth, prompt, bundle) -> float:
    text = _text(bundle, [prompt(n) for n in names])
    pred = np.asarray(names)[np.argmax(emb @ text.T, axis=1)]
    return float(np.mean(pred == truth))


def modality_gap(image: np.ndarray, text: np.ndarray, labels: np.ndarray) -> dict:
    """Where the text embeddings sit among the image embeddings (Liang et al. 2022, "Mind the Gap").

    image, text: (N, D) L2-normalised, row i of `text` the embedding of row i's label prompt;
    labels: (N,). Returns gap = ||mean_i x_i - mean_i t_i|| (the distance between the two
    modalities' centres), cos_paired = mean_i x_i . t_i, and cos_image_same / cos_image_other =
    mean x_i . x_j over the pairs i != j whose labels are equal / differ. A text embedding that
    stands in for an image goal well has cos_paired near cos_image_same."""
    image, text, labels = np.asarray(image, np.float64), np.asarray(text, np.float64), np.asarray(labels)
    if image.shape != text.shape or image.ndim != 2 or labels.shape != image.shape[:1]:
        raise ValueError(f"modality_gap: image {image.shape}, text {text.shape} and labels {labels.shape} "
                         "must be (N, D), (N, D) and (N,)")
    n = len(image)
    total = np.sum(image.sum(0) ** 2) - np.sum(image * image)   # sum over i != j of x_i . x_j
    same, same_pairs = 0.0, 0
    for c in np.unique(labels):
        x = image[labels == c]
        same += np.sum(x.sum(0) ** 2) - np.sum(x * x)
        same_pairs += len(x) * (len(x) - 1)
    other_pairs = n * (n - 1) - same_pairs
    if same_pairs == 0 or other_pairs == 0:
        raise ValueError("modality_gap: needs two views of one label and views of two labels")
    return {"gap": float(np.linalg.norm(image.mean(0) - text.mean(0))),
            "cos_paired": float(np.mean(np.sum(image * text, axis=1))),
            "cos_image_same": float(same / same_pairs), "cos_image_other": float((total - same) / other_pairs)}


def zero_shot(bundle, ds: vdata.Dataset) -> dict:
    """The module docstring's figures (fractions in [0, 1]) over the object views of `ds`."""
    obj = ds.object_id >= 0
    if not obj.any():
        raise ValueError("zero_shot: the dataset has no object views")
    emb = image_embeddings(bundle, ds.images[obj])
    cat, col, mat, house, desc = (np.asarray(a)[obj] for a in (ds.category, ds.color, ds.material, ds.house,
                                                               ds.description))
    coloured = cat != "window"
    out = {"views": int(obj.sum()),
           "category_top1": _top1(emb, OBJECT_CATEGORIES, cat, vdata.category_prompt, bundle),
           "color_top1": _top1(emb[coloured], COLOR_NAMES, col[coloured], vdata.color_prompt, bundle),
           "material_top1": _top1(emb, MATERIALS, mat, vdata.material_prompt, bundle)}
    ranks = np.empty(len(desc), np.int64)
    for h in np.unique(house):
        rows = np.flatnonzero(house == h)
        texts = sorted(set(desc[rows]))
        scores = emb[rows] @ _text(bundle, texts).T
        truth = scores[np.arange(len(rows)), [texts.index(d) for d in desc[rows]]]
        ranks[rows] = (scores > truth[:, None]).sum(axis=1)
    out["retrieval_r1"] = float(np.mean(ranks < 1))
    out["retrieval_r5"] = float(np.mean(ranks < 5))
    out["descriptions_per_house"] = float(np.mean([len(set(desc[house == h])) for h in np.unique(house)]))
    names = sorted(set(cat))
    prompts = _text(bundle, [object_prompt(c) for c in names])      # the ObjectNav goal: the bare name
    out["modality_gap"] = modality_gap(emb, prompts[[names.index(c) for c in cat]], cat)
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m psljax.vlm.report", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="psljax/world-small", help="a load_clip name")
    p.add_argument("--pretrained", default=None, help="load_clip's pretrained (default: the shipped weights)")
    p.add_argument("--houses", type=int, default=24, help="test-split houses (about 50 object views each)")
    p.add_argument("--images", type=int, default=1500)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--card", default=None, help="a card .json to record the figures in (key 'zero_shot')")
    return p.parse_args(argv)


def main(argv=None) -> None:
    import psljax.vlm  # noqa: F401  registers psljax/world-small

    args = parse_args(argv)
    ds = vdata.make_dataset(house_seeds("test", args.houses), args.images, seed=args.seed, random_views=False,
                            progress=True)
    trained = load_clip(args.model, args.pretrained)
    floor = load_clip(args.model, "random", seed=args.seed) if args.model == "psljax/world-small" else None
    figures = {"houses": f"test:{args.houses}", "model_id": trained.model_id, "trained": zero_shot(trained, ds)}
    if floor is not None:
        figures["random_weights"] = zero_shot(floor, ds)
    print(json.dumps(figures, indent=1))
    if args.card:
        with open(args.card) as f:
            card = json.load(f)
        card["zero_shot"] = figures
        with open(args.card, "w") as f:
            json.dump(card, f, indent=1, sort_keys=True)


if __name__ == "__main__":
    main()
