"""Text goal queries for zero-shot evaluation (paper Sec. 4.4 and supplementary G).

ObjectNav: the CLIP text embedding of the category through a prompt template (default the bare
"{object}", as ZSON's and PSL's code embed it; the paper's instruction is "Find a {object}.",
`eval.py --object-template`). Category ids are spoken as words: `tv_monitor` -> "tv monitor".

InstanceNav text goals: the intrinsic description is parsed into attribute-noun bindings
("a beige leather sofa near ..." -> "beige leather sofa"), and the query is
z_T = (z_T_int + z_T_ext) / 2 of the L2-normalised CLIP text embeddings of the bindings and of the
extrinsic description (REFERENCE.md).

Part-of-speech tags come from NLTK's averaged perceptron tagger when its data is installed
(`nltk.data.find('taggers/averaged_perceptron_tagger_eng')`). Where it is not (it is not on our
machines and cannot be downloaded there), a rule-based tagger over our world's vocabulary stands
in: colour, material and size words of `envs.scene` and common attribute words are adjectives,
the words of `envs.scene`'s object categories and room types and other household nouns are nouns, a closed list of function words keeps its classes,
and any other word is a noun unless it has an adjective suffix (-ish, -ic, -ous, -ful, -al, -ive,
-ed); a hyphenated word takes the class of its last part. `tagger_name()` says which one is in use.
"""
from __future__ import annotations

import functools
import re
from typing import Callable, Sequence

import numpy as np

from envs.scene import COLOR_NAMES, MATERIALS, OBJECT_CATEGORIES, ROOM_TYPES, SIZES
from psljax.clip import l2_normalize

DEFAULT_OBJECT_TEMPLATE = "{object}"  # the bare category name, as ZSON and PSL embed it
EncodeText = Callable[[Sequence[str]], np.ndarray]  # list of n strings -> (n, D) text embeddings

SIZE_WORDS = SIZES + ("big", "tiny", "huge", "tall", "short", "long", "wide", "narrow", "little")
OTHER_ADJECTIVES = ("light", "dark", "bright", "pale", "grey", "silver", "golden", "gold", "transparent",
                    "shiny", "matte", "soft", "round", "square", "rectangular", "modern", "old", "new",
                    "striped", "patterned", "plain", "wooden", "metallic", "floral", "checkered", "cream",
                    "grayish", "greyish", "potted", "single", "double", "flat", "low", "high", "clean")
HOUSEHOLD_NOUNS = ("drawer", "pot", "vase", "cushion", "pillow", "blanket", "rug", "carpet", "wall", "floor",
                   "door", "curtain", "shower", "mirror", "picture", "painting", "frame", "television",
                   "screen", "couch", "armchair", "stool", "bench", "leaves", "leaf", "flower", "flowers",
                   "branches", "legs", "seat", "base", "room", "corner")
_CLOSED = {  # Penn Treebank tags of function words
    **{w: "DT" for w in ("a", "an", "the", "this", "that", "these", "those", "some", "each", "every")},
    **{w: "IN" for w in ("of", "with", "in", "on", "near", "beside", "by", "at", "from", "under", "over",
                         "behind", "between", "next", "against", "above", "below", "into", "to", "for", "around",
                         "across", "inside", "outside", "along", "toward", "towards", "as", "like")},
    **{w: "CC" for w in ("and", "or", "but")},
    **{w: "VBZ" for w in ("is", "has", "sits", "stands")},
    **{w: "VBP" for w in ("are", "have")},
    **{w: "VBN" for w in ("made", "placed", "located", "covered", "surrounded", "positioned")},
    **{w: "PRP" for w in ("it", "its", "they", "their")},
    **{w: "RB" for w in ("very", "also", "slightly", "there")},
    **{w: "CD" for w in ("one", "two", "three", "four", "five", "six")},
}
_ADJ_SUFFIXES = ("ish", "ic", "ous", "ful", "al", "ive", "ed")


def category_words(category: str) -> str:
    """A category id as words: 'tv_monitor' -> 'tv monitor'."""
    return category.replace("_", " ")


@functools.cache
def _vocabulary() -> tuple[frozenset, frozenset]:
    adjectives = frozenset(COLOR_NAMES) | frozenset(MATERIALS) | frozenset(SIZE_WORDS) | frozenset(OTHER_ADJECTIVES)
    names = OBJECT_CATEGORIES + ROOM_TYPES
    nouns = frozenset(w for c in names for w in category_words(c).split()) | frozenset(HOUSEHOLD_NOUNS)
    return adjectives, nouns


@functools.cache
def _nltk_tagger_available() -> bool:
    try:
        import nltk
        nltk.data.find("taggers/averaged_perceptron_tagger_eng")
        return True
    except (ImportError, LookupError):
        return False


def tagger_name() -> str:
    """'nltk' when NLTK's perceptron tagger data is installed, else 'rules' (module doc)."""
    return "nltk" if _nltk_tagger_available() else "rules"


def tokenize(text: str) -> list[str]:
    """Lower-case word tokens and punctuation marks: 'A red, wooden chair.' -> [a, red, ,, wooden, chair, .]."""
    return re.findall(r"[a-z0-9]+(?:[-'][a-z0-9]+)*|[^\sa-z0-9]", text.lower())


def rule_tag(tokens: Sequence[str]) -> list[tuple[str, str]]:
    """The fallback tagger: Penn Treebank tags (JJ, NN, DT, IN, ...) from our vocabulary (module doc)."""
    adjectives, nouns = _vocabulary()
    tags = []
    for t in tokens:
        if "-" in t:
            tags.append((t, rule_tag([t.rsplit("-", 1)[1]])[0][1]))
        elif not re.match(r"[a-z0-9]", t):
            tags.append((t, t))
        elif t in _CLOSED:
            tags.append((t, _CLOSED[t]))
        elif t in adjectives:
            tags.append((t, "JJ"))
        elif t in nouns:
            tags.append((t, "NN"))
        elif t.isdigit():
            tags.append((t, "CD"))
        else:
            tags.append((t, "JJ" if t.endswith(_ADJ_SUFFIXES) and len(t) > 4 else "NN"))
    return tags


def pos_tag(tokens: Sequence[str], tagger: str | None = None) -> list[tuple[str, str]]:
    """Tag tokens with NLTK's perceptron tagger or the rule tagger; tagger None picks `tagger_name()`."""
    tagger = tagger or tagger_name()
    if tagger == "nltk":
        import nltk
        return [(w, t) for w, t in nltk.pos_tag(list(tokens))]
    if tagger == "rules":
        return rule_tag(tokens)
    raise ValueError(f"tagger = {tagger!r}: expected 'nltk' or 'rules'")


def attribute_bindings(text: str, tagger: str | None = None) -> list[tuple[tuple[str, ...], str]]:
    """Attribute-noun bindings of a description: each maximal run of adjectives and nouns that ends in
    a noun gives (attributes, head noun), the head being the run's last noun.

    >>> attribute_bindings("a small red plastic chair", tagger="rules")
    [(('small', 'red', 'plastic'), 'chair')]
    """
    bindings, run = [], []
    for word, tag in pos_tag(tokenize(text), tagger) + [(".", ".")]:
        if tag.startswith(("JJ", "NN")):
            run.append((word, tag))
            continue
        while run and not run[-1][1].startswith("NN"):
            run.pop()
        if run:
            bindings.append((tuple(w for w, _ in run[:-1]), run[-1][0]))
        run = []
    return bindings


def bindings_text(text: str, tagger: str | None = None) -> str:
    """The bindings of `text` organised in order as one phrase: 'beige leather sofa, wooden legs'.
    Falls back to the text itself when no binding is found."""
    found = attribute_bindings(text, tagger)
    return ", ".join(" ".join(attrs + (noun,)) for attrs, noun in found) if found else text.strip()


def clip_text_encoder(clip) -> EncodeText:
    """An EncodeText for a `psljax.clip.CLIPBundle`: tokenize, then its jitted text tower
    (embeddings not normalised)."""
    import jax
    import jax.numpy as jnp

    from psljax.clip import encode_text, tokenize

    run = jax.jit(lambda params, tokens: encode_text(clip, params, tokens))
    return lambda texts: np.asarray(run(clip.params["text"], jnp.asarray(tokenize(list(texts), clip))))


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    if not np.all(np.isfinite(x)):
        raise ValueError("text embedding holds non-finite values")
    return np.asarray(l2_normalize(x))


def object_prompt(category: str, template: str = DEFAULT_OBJECT_TEMPLATE) -> str:
    """The ObjectNav instruction for a category: template with {object} = category words."""
    if "{object}" not in template:
        raise ValueError(f"object prompt template {template!r} has no '{{object}}' placeholder")
    return template.format(object=category_words(category))


def object_text_query(encode_text_fn: EncodeText, categories: str | Sequence[str],
                      template: str = DEFAULT_OBJECT_TEMPLATE) -> np.ndarray:
    """L2-normalised CLIP text embeddings of ObjectNav prompts: (D,) for one category, (C, D) for a list."""
    names = [categories] if isinstance(categories, str) else list(categories)
    z = _unit(encode_text_fn([object_prompt(c, template) for c in names]))
    return z[0] if isinstance(categories, str) else z


def instance_text_query(encode_text_fn: EncodeText, intrinsic: str, extrinsic: str,
                        tagger: str | None = None) -> np.ndarray:
    """InstanceNav text query (D,): (unit(z_T_int) + unit(z_T_ext)) / 2, z_T_int the text embedding
    of the intrinsic description's attribute bindings, z_T_ext that of the extrinsic description."""
    if not intrinsic.strip() or not extrinsic.strip():
        raise ValueError("instance text goal needs non-empty intrinsic and extrinsic descriptions")
    z = _unit(encode_text_fn([bindings_text(intrinsic, tagger), extrinsic.strip()]))
    return (z[0] + z[1]) / 2.0
