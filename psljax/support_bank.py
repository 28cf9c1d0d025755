"""The support bank and semantic expansion inference (paper Sec. 4.4, Eq. 3).

During training a support set V of goal-view embeddings is kept without category labels: a new
embedding joins only if its cosine similarity to every member is below lambda (0.8), up to a
capacity (the paper ends with about 0.1M vectors). At inference a text embedding z_T retrieves

    z_R = sum_i softmax_i(g(z_T, v_i)) v_i,    g(a, b) = tau * a.b / (|a| |b|)        (Eq. 3)

a similarity-weighted mean of bank members, which stands in for an image goal embedding.

The bank lives in fixed-shape padded arrays (`SupportBank`) so that building and retrieval are
jitted once. Retrieval streams the bank in row chunks with an online softmax, so each chunk is read
from memory once per query batch and the (Q, N) logits are never materialised.

Benchmark: `python -m psljax.support_bank --bench` prints queries/s and the bank-read GB/s of
retrieval against a 100,000 x 1024 bank.
"""
from __future__ import annotations

import argparse
import functools

import chex
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs.timing import timed
from psljax.clip import l2_normalize
from psljax.goal_store import check_temperature, load_checked_npz, save_checked_npz

PAPER_THRESHOLD = 0.8        # lambda of Sec. 4.4
DEFAULT_CAPACITY = 100_000   # about the 0.1M vectors the paper ends with (best in its Fig. VI)
SUPPORT_BANK_FILE = "support_bank.npz"  # saved beside a checkpoint under this name


@flax.struct.dataclass
class SupportBank:
    """A padded support set of L2-normalised image embeddings.

    embeddings: (N_cap, D) float16 or float32, rows [0, count) are members, the rest zeros.
    mask: (N_cap,) bool, True for members. count: () int32 number of members.
    threshold: the paper's lambda; a candidate joins only if cos(candidate, member) < threshold for
    every member. clip_id: the CLIP model the embeddings came from (e.g. "RN50/openai").
    """

    embeddings: jax.Array
    mask: jax.Array
    count: jax.Array
    threshold: float = flax.struct.field(pytree_node=False, default=PAPER_THRESHOLD)
    clip_id: str = flax.struct.field(pytree_node=False, default="")

    @property
    def capacity(self) -> int:
        return int(self.embeddings.shape[0])

    @property
    def members(self) -> np.ndarray:
        """(count, D) the member rows, as a NumPy array."""
        return np.asarray(self.embeddings[: int(self.count)])


def empty_bank(capacity: int, dim: int, *, threshold: float = PAPER_THRESHOLD, clip_id: str = "",
               dtype=jnp.float16) -> SupportBank:
    """A bank with no members: embeddings (capacity, dim) zeros of `dtype`."""
    if capacity <= 0 or dim <= 0:
        raise ValueError(f"support bank capacity and dim must be positive, got {capacity} and {dim}")
    if not -1.0 <= threshold <= 1.0:
        raise ValueError(f"support bank threshold (lambda) = {threshold}: must be a cosine in [-1, 1]")
    return SupportBank(embeddings=jnp.zeros((capacity, dim), dtype), mask=jnp.zeros((capacity,), bool),
                       count=jnp.int32(0), threshold=float(threshold), clip_id=clip_id)


@functools.partial(jax.jit, static_argnames=("active",))
def _add_chunk(bank: SupportBank, candidates: jax.Array, valid: jax.Array, active: int) -> SupportBank:
    """Offer (M, D) candidates to the bank in order; `valid` (M,) marks real rows (not padding);
    `active` (static) >= count bounds the rows compared against, so the cost follows the fill.

    Against the current members one (M, active) matmul suffices; conflicts inside the chunk are
    then resolved in candidate order by a scan over the (M, M) similarity matrix, so the result
    equals offering the candidates one at a time.
    """
    cand = l2_normalize(candidates).astype(bank.embeddings.dtype)
    c32 = cand.astype(jnp.float32)
    to_bank = jnp.einsum("md,nd->mn", cand, bank.embeddings[:active], preferred_element_type=jnp.float32)
    member = bank.mask[None, :active]
    far_from_bank = jnp.all(jnp.where(member, to_bank, -jnp.inf) < bank.threshold, axis=1)
    within = c32 @ c32.T
    room = bank.capacity - bank.count

    def offer(carry, i):
        accepted, n_added = carry
        clash = jnp.any(accepted & (within[i] >= bank.threshold))
        join = valid[i] & far_from_bank[i] & ~clash & (n_added < room)
        return (accepted.at[i].set(join), n_added + join.astype(jnp.int32)), None

    m = cand.shape[0]
    (accepted, n_added), _ = jax.lax.scan(offer, (jnp.zeros((m,), bool), jnp.int32(0)), jnp.arange(m))
    slot = jnp.where(accepted, bank.count + jnp.cumsum(accepted) - 1, bank.capacity)
    return bank.replace(
        embeddings=bank.embeddings.at[slot].set(cand, mode="drop"),
        mask=bank.mask.at[slot].set(True, mode="drop"),
        count=bank.count + n_added,
    )


def _active_rows(count: int, capacity: int) -> int:
    """Rows to compare against: the next power of two >= count (at least 1024), at most capacity,
    so a growing bank compiles about log2(capacity / 1024) variants."""
    return min(capacity, max(1024, 1 << max(count - 1, 0).bit_length()))


def add_to_bank(bank: SupportBank, candidates, chunk_size: int = 1024) -> SupportBank:
    """Offer (N, D) candidate embeddings to `bank` in row order (Sec. 4.4 rule, see module doc).

    Candidates are L2-normalised and cast to the bank's dtype before comparison, so membership is
    decided on the values that are stored. Raises AssertionError on a shape mismatch and ValueError
    on non-finite or all-zero candidates. Deterministic: the same candidates in the same order give
    the same bank.
    """
    candidates = np.asarray(candidates, np.float32)
    d = bank.embeddings.shape[1]
    chex.assert_shape(candidates, (None, d), custom_message=f"add_to_bank: candidates must be (N, {d}) "
                      "with D the bank's embedding dim")
    if not np.all(np.isfinite(candidates)):
        rows = np.flatnonzero(~np.all(np.isfinite(candidates), axis=1))
        raise ValueError(f"support bank candidates hold non-finite values in rows {rows[:8].tolist()}")
    if np.any(np.linalg.norm(candidates, axis=1) == 0):
        raise ValueError("support bank candidates hold all-zero rows (no direction)")
    n = candidates.shape[0]
    m = min(chunk_size, max(n, 1))
    padded = np.zeros((-(-n // m) * m, candidates.shape[1]), np.float32)
    padded[:n] = candidates
    valid = np.arange(padded.shape[0]) < n
    for start in range(0, n, m):
        active = _active_rows(int(bank.count), bank.capacity)
        bank = _add_chunk(bank, padded[start:start + m], valid[start:start + m], active=active)
    return bank


def build_support_bank(embeddings, *, threshold: float = PAPER_THRESHOLD, capacity: int = DEFAULT_CAPACITY,
                       clip_id: str = "", dtype=jnp.float16, chunk_size: int = 1024) -> SupportBank:
    """A new bank from (N, D) goal-view embeddings offered in order (no labels used)."""
    embeddings = np.asarray(embeddings)
    if embeddings.ndim != 2:
        raise ValueError(f"support bank embeddings must be (N, D), got shape {embeddings.shape}")
    bank = empty_bank(capacity, embeddings.shape[1], threshold=threshold, clip_id=clip_id, dtype=dtype)
    return add_to_bank(bank, embeddings, chunk_size)


def support_bank_from_store(store, *, threshold: float = PAPER_THRESHOLD, capacity: int = DEFAULT_CAPACITY,
                            dtype=jnp.float16, chunk_size: int = 1024) -> SupportBank:
    """The bank of a goal-view store's kept views (`psljax.goal_store.GoalViewStore`), offered in
    house, goal, view order (the goal images training shows), with the store's CLIP id."""
    emb = np.asarray(store.embeddings, np.float32)
    return build_support_bank(emb.reshape(-1, emb.shape[-1]), threshold=threshold, capacity=capacity,
                              clip_id=store.settings.clip_id, dtype=dtype, chunk_size=chunk_size)


# ----------------------------------------------------------------------------------------------
# Retrieval (Eq. 3).


def semantic_expansion(query: jax.Array, bank: jax.Array, temperature: float, mask: jax.Array | None = None,
                       *, chunk_size: int | None = None) -> jax.Array:
    """Paper Eq. 3: z_R = sum_i softmax_i(tau * cos(z_T, v_i)) v_i.

    query (..., D) text embeddings z_T (any norm); bank (N, D) members v_i (any norm, any float
    dtype; the matmuls run in the bank's dtype with float32 accumulation); temperature tau (CLIP's
    logit scale, 100 for OpenAI CLIP); mask (N,) bool, False rows are padding and get no weight.
    Returns (..., D) float32, not re-normalised. Jittable. An all-masked bank gives NaN (0/0): check
    emptiness outside jit (`retrieve_goal` does).

    chunk_size streams the bank in row chunks with an online softmax (the last chunk overlaps the
    previous one and masks the overlap), so memory stays (Q, chunk) and each chunk is read once.

    >>> bank = jnp.eye(3)
    >>> z = semantic_expansion(jnp.array([1.0, 0.0, 0.0]), bank, 100.0)
    >>> bool(jnp.allclose(z, jnp.array([1.0, 0.0, 0.0]), atol=1e-6))
    True
    """
    n, d = bank.shape
    if n == 0:
        raise ValueError("semantic_expansion: the bank is empty (N = 0); Eq. 3 needs at least one member")
    chex.assert_shape(query, (..., d), custom_message=f"semantic_expansion: query must be (..., {d}) "
                      "with D the bank's embedding dim")
    check_temperature(temperature, "semantic_expansion")
    if mask is not None:
        chex.assert_shape(mask, (n,), custom_message=f"semantic_expansion: mask must be ({n},) with N the "
                          "bank's row count")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"semantic_expansion: chunk_size = {chunk_size} must be >= 1 (or None)")
    lead = query.shape[:-1]
    q = l2_normalize(query.reshape(-1, d)).astype(bank.dtype)
    c = n if chunk_size is None else min(int(chunk_size), n)
    mask = jnp.ones((n,), bool) if mask is None else mask

    def step(i, carry):
        run_max, run_sum, acc = carry
        start = jnp.minimum(i * c, n - c)
        rows = jax.lax.dynamic_slice_in_dim(bank, start, c)
        keep = jax.lax.dynamic_slice_in_dim(mask, start, c) & (start + jnp.arange(c) >= i * c)
        inv_norm = jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(rows.astype(jnp.float32)), -1), 1e-24))
        dots = jnp.einsum("qd,nd->qn", q, rows, preferred_element_type=jnp.float32)
        logits = jnp.where(keep[None, :], temperature * dots * inv_norm[None, :], -jnp.inf)
        new_max = jnp.maximum(run_max, jnp.max(logits, axis=1))
        shift = jnp.where(jnp.isfinite(new_max), new_max, 0.0)
        scale = jnp.exp(run_max - shift)
        p = jnp.exp(logits - shift[:, None])
        acc = acc * scale[:, None] + jnp.einsum("qn,nd->qd", p.astype(bank.dtype), rows,
                                                preferred_element_type=jnp.float32)
        return new_max, run_sum * scale + jnp.sum(p, axis=1), acc

    qn = q.shape[0]
    init = (jnp.full((qn,), -jnp.inf), jnp.zeros((qn,)), jnp.zeros((qn, d)))
    _, total, acc = jax.lax.fori_loop(0, -(-n // c), step, init)
    return (acc / total[:, None]).reshape(*lead, d)


def nearest_neighbour(query: jax.Array, bank: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """The ablation's nearest-neighbour retrieval: the member of highest cosine to each query.

    query (..., D), bank (N, D), mask (N,) bool. Returns (..., D) float32 bank rows. Jittable.
    """
    d = bank.shape[1]
    chex.assert_shape(query, (..., d), custom_message=f"nearest_neighbour: query must be (..., {d}) "
                      "with D the bank's embedding dim")
    cos = l2_normalize(query) @ l2_normalize(bank).T
    if mask is not None:
        cos = jnp.where(mask, cos, -jnp.inf)
    return bank[jnp.argmax(cos, axis=-1)].astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("nearest", "chunk_size"))
def _retrieve(query, embeddings, mask, temperature, nearest, chunk_size):
    z = (nearest_neighbour(query, embeddings, mask) if nearest
         else semantic_expansion(query, embeddings, temperature, mask, chunk_size=chunk_size))
    return l2_normalize(z)


def retrieve_goal(bank: SupportBank, query, temperature: float, *, nearest: bool = False,
                  chunk_size: int | None = 8192) -> jax.Array:
    """Goal embeddings (..., D) for text queries (..., D): Eq. 3 (or the nearest member when
    `nearest`), then L2-normalised like the image goal embeddings the agent was trained on.

    The Python boundary for retrieval: before anything compiles, raises ValueError for an empty
    bank or non-finite queries and AssertionError for a dimension mismatch.
    """
    query = jnp.asarray(query, jnp.float32)
    if int(bank.count) == 0:
        raise ValueError("support bank is empty: semantic expansion needs at least one member")
    d = bank.embeddings.shape[1]
    chex.assert_shape(query, (..., d), custom_message=f"retrieve_goal: query must be (..., {d}) "
                      "with D the support bank's embedding dim")
    if not bool(jnp.all(jnp.isfinite(query))):
        raise ValueError("retrieve_goal: query holds non-finite values")
    check_temperature(temperature, "retrieve_goal")
    return _retrieve(query, bank.embeddings, bank.mask, jnp.float32(temperature), nearest, chunk_size)


# ----------------------------------------------------------------------------------------------
# Files.


def save_support_bank(bank: SupportBank, path: str) -> None:
    """Write the members, lambda, CLIP id and capacity to `path` (.npz) with a SHA-256, atomically."""
    save_checked_npz(path, {"members": bank.members},
                     {"threshold": float(bank.threshold), "clip_id": bank.clip_id, "capacity": bank.capacity})


def load_support_bank(path: str, clip_id: str | None = None) -> SupportBank:
    """Read a bank written by `save_support_bank`.

    Raises ValueError naming the file when it is missing, truncated, corrupt (checksum), from
    another format version, or made with a CLIP model other than `clip_id` (when given).
    """
    arrays, meta = load_checked_npz(path, ("members",), "support bank")
    members, cap, file_clip = arrays["members"], int(meta["capacity"]), str(meta["clip_id"])
    if clip_id is not None and clip_id != file_clip:
        raise ValueError(f"support bank file {path} was made with CLIP model {file_clip!r}, "
                         f"but {clip_id!r} is in use")
    if members.ndim != 2 or members.shape[0] > cap or not np.all(np.isfinite(members)):
        raise ValueError(f"support bank file {path}: members {members.shape} do not fit capacity {cap} "
                         "or hold non-finite values")
    n = members.shape[0]
    emb = np.zeros((cap, members.shape[1]), members.dtype)
    emb[:n] = members
    return SupportBank(embeddings=jnp.asarray(emb), mask=jnp.asarray(np.arange(cap) < n),
                       count=jnp.int32(n), threshold=float(meta["threshold"]), clip_id=file_clip)


# ----------------------------------------------------------------------------------------------
# Benchmark.


def benchmark(num_bank: int = 100_000, dim: int = 1024, batch_sizes=(1, 16, 64, 256),
              chunk_size: int | None = 8192, dtype=jnp.float16, repeats: int = 5) -> list[dict]:
    """Time `semantic_expansion` on a random (num_bank, dim) bank; one row per query batch size
    (chunk_size None: the whole bank as one chunk, i.e. the plain two-matmul form).

    GB/s counts the bank read once per batch (num_bank * dim * itemsize bytes), the memory bound
    a streaming implementation can reach.
    """
    key_b, key_q = jax.random.split(jax.random.PRNGKey(0))
    bank = l2_normalize(jax.random.normal(key_b, (num_bank, dim))).astype(dtype)
    mask = jnp.ones((num_bank,), bool)
    fn = jax.jit(functools.partial(semantic_expansion, temperature=100.0, chunk_size=chunk_size))
    bank_bytes = num_bank * dim * jnp.dtype(dtype).itemsize
    rows = []
    for q in batch_sizes:
        query = jax.random.normal(jax.random.fold_in(key_q, q), (q, dim))
        dt = timed(lambda: fn(query, bank, mask=mask), repeats, pipelined=True).median_s
        rows.append(dict(batch=q, seconds=dt, queries_per_s=q / dt, bank_gb_per_s=bank_bytes / dt / 1e9))
    return rows


def copy_bandwidth(num_bank: int = 100_000, dim: int = 1024, dtype=jnp.float16, repeats: int = 5) -> dict:
    """The card's measured bandwidth on the same bank, as peers of `benchmark`'s GB/s: a jitted copy
    (bank + 1, bytes read plus written) and a column sum (bytes read once, as retrieval reads them)."""
    bank = jax.random.normal(jax.random.PRNGKey(1), (num_bank, dim)).astype(dtype)
    nbytes = num_bank * dim * jnp.dtype(dtype).itemsize
    out = {}
    for name, fn, moved in (("copy_gb_per_s", jax.jit(lambda b: b + 1), 2 * nbytes),
                            ("read_gb_per_s", jax.jit(lambda b: b.sum(0, dtype=jnp.float32)), nbytes)):
        out[name] = moved / timed(lambda: fn(bank), repeats, pipelined=True).median_s / 1e9
    return out


def _main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bench", action="store_true", help="time retrieval against a random bank")
    p.add_argument("--num-bank", type=int, default=100_000)
    p.add_argument("--dim", type=int, default=1024)
    p.add_argument("--batch-sizes", type=str, default="1,16,64,256")
    p.add_argument("--chunk-size", type=int, default=8192, help="bank rows per streamed chunk; 0: one chunk")
    p.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default="float16")
    p.add_argument("--json", default=None, help="also write the rows and the bandwidth peers here")
    args = p.parse_args(argv)
    if not args.bench:
        p.error("nothing to do: pass --bench")
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind}; bank {args.num_bank} x {args.dim} {args.dtype}, "
          f"chunk {args.chunk_size}")
    rows = benchmark(args.num_bank, args.dim, tuple(int(b) for b in args.batch_sizes.split(",")),
                     args.chunk_size or None, jnp.dtype(args.dtype))
    print(f"{'batch':>6} {'ms/batch':>10} {'queries/s':>12} {'bank GB/s':>10}")
    for r in rows:
        print(f"{r['batch']:>6} {r['seconds'] * 1e3:>10.2f} {r['queries_per_s']:>12.1f} {r['bank_gb_per_s']:>10.1f}")
    peer = copy_bandwidth(args.num_bank, args.dim, jnp.dtype(args.dtype))
    print(f"same card, same bank: copy {peer['copy_gb_per_s']:.1f} GB/s (read + write), column sum "
          f"{peer['read_gb_per_s']:.1f} GB/s (read); best retrieval = "
          f"{100 * max(r['bank_gb_per_s'] for r in rows) / peer['read_gb_per_s']:.0f} % of the read figure, "
          f"{100 * max(r['bank_gb_per_s'] for r in rows) / peer['copy_gb_per_s']:.0f} % of the copy figure")
    if args.json:
        import json

        with open(args.json, "w") as f:
            json.dump({"device": dev.device_kind, "num_bank": args.num_bank, "dim": args.dim, "dtype": args.dtype,
                       "rows": rows, **peer}, f, indent=1)


if __name__ == "__main__":
    _main()
