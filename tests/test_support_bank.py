"""Support bank: label-free dedup vs a sequential NumPy loop, Eq. 3 vs NumPy, files and errors."""
import doctest

import chex
import jax.numpy as jnp
import numpy as np
import pytest

from psljax import support_bank as sb


def sequential_bank(x: np.ndarray, threshold: float, capacity: int, dtype) -> list[int]:
    """The paper's rule offered one candidate at a time: join iff cos < lambda to every member.
    Returns the indices of the candidates that joined."""
    members, joined = np.zeros((0, x.shape[1])), []
    for i, v in enumerate(x):
        v = (v / np.linalg.norm(v)).astype(dtype).astype(np.float64)
        if len(joined) < capacity and np.all(members @ v < threshold):
            members = np.vstack([members, v])
            joined.append(i)
    return joined


def clustered(n: int, d: int, seed: int) -> np.ndarray:
    """Low-dimensional points around a few centres, so that many pairs exceed lambda."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(6, d))
    return (centres[rng.integers(0, 6, n)] + 0.6 * rng.normal(size=(n, d))).astype(np.float32)


@pytest.mark.parametrize("capacity,chunk,dtype", [(1000, 64, np.float32), (25, 50, np.float32),
                                                  (1000, 128, np.float16)])
def test_dedup_matches_sequential_loop(capacity, chunk, dtype):
    x = clustered(700, 8, seed=capacity)
    joined = sequential_bank(x, 0.8, capacity, dtype)
    want = x[joined] / np.linalg.norm(x[joined], axis=1, keepdims=True)
    bank = sb.build_support_bank(x, threshold=0.8, capacity=capacity, dtype=dtype, chunk_size=chunk)
    got = bank.members.astype(np.float64)
    assert 5 < len(joined) < 700 and (capacity > len(joined) or len(joined) == capacity)
    chex.assert_equal_shape([got, want])
    np.testing.assert_allclose(got, want, atol=1e-6 if dtype == np.float32 else 1e-3)
    assert int(bank.mask.sum()) == int(bank.count) == len(joined)
    assert not np.any(np.asarray(bank.embeddings[len(joined):], np.float32))
    off = got @ got.T - 2 * np.eye(len(got))
    assert off.max() < 0.8


def test_dedup_past_the_first_compare_block():
    """More than 1024 members: the rows compared against grow (1024 -> 2048) between chunks."""
    rng = np.random.default_rng(8)
    x = rng.normal(size=(1400, 32)).astype(np.float32)
    x = np.concatenate([x, x[rng.integers(0, 1400, 300)] + 0.05 * rng.normal(size=(300, 32))]).astype(np.float32)
    joined = sequential_bank(x, 0.8, 5000, np.float32)
    bank = sb.build_support_bank(x, capacity=5000, dtype=np.float32, chunk_size=256)
    assert 1024 < len(joined) < len(x) and int(bank.count) == len(joined)
    np.testing.assert_allclose(bank.members, x[joined] / np.linalg.norm(x[joined], axis=1, keepdims=True), atol=1e-6)


def test_adding_in_two_calls_equals_one():
    x = clustered(300, 8, seed=3)
    whole = sb.build_support_bank(x, capacity=500, dtype=np.float32, chunk_size=32)
    part = sb.build_support_bank(x[:130], capacity=500, dtype=np.float32, chunk_size=32)
    part = sb.add_to_bank(part, x[130:], chunk_size=32)
    np.testing.assert_array_equal(whole.members, part.members)


def test_bad_candidates_rejected():
    bank = sb.empty_bank(10, 4)
    with pytest.raises(ValueError, match="non-finite"):
        sb.add_to_bank(bank, np.array([[1.0, 0, 0, 0], [np.nan, 0, 0, 0]]))
    with pytest.raises(AssertionError, match=r"add_to_bank: candidates must be \(N, 4\)"):
        sb.add_to_bank(bank, np.ones((3, 5)))
    with pytest.raises(ValueError, match="all-zero"):
        sb.add_to_bank(bank, np.zeros((1, 4)))
    with pytest.raises(ValueError, match="threshold"):
        sb.empty_bank(10, 4, threshold=1.5)


def numpy_expansion(q: np.ndarray, bank: np.ndarray, tau: float, mask: np.ndarray) -> np.ndarray:
    out = np.zeros(q.shape[:-1] + (bank.shape[1],))
    for idx in np.ndindex(q.shape[:-1]):
        z = q[idx] / np.linalg.norm(q[idx])
        logits = np.array([tau * z @ v / np.linalg.norm(v) if m else -np.inf for v, m in zip(bank, mask)])
        w = np.exp(logits - logits.max())
        out[idx] = (w / w.sum()) @ bank
    return out


@pytest.mark.parametrize("chunk", [None, 7, 16])
def test_semantic_expansion_matches_numpy(chunk):
    rng = np.random.default_rng(1)
    bank = rng.normal(size=(40, 16))
    mask = rng.random(40) < 0.7
    bank[~mask] *= 50.0  # padding rows must get no weight whatever they hold
    q = rng.normal(size=(2, 3, 16))
    got = sb.semantic_expansion(jnp.asarray(q, jnp.float32), jnp.asarray(bank, jnp.float32), 10.0,
                                jnp.asarray(mask), chunk_size=chunk)
    chex.assert_shape(got, (2, 3, 16))
    np.testing.assert_allclose(got, numpy_expansion(q, bank, 10.0, mask), rtol=1e-4, atol=1e-5)


def test_semantic_expansion_float16_bank_and_doc_example():
    rng = np.random.default_rng(2)
    bank = rng.normal(size=(64, 32))
    bank /= np.linalg.norm(bank, axis=1, keepdims=True)
    q = rng.normal(size=(5, 32))
    bank16 = bank.astype(np.float16)
    got = sb.semantic_expansion(jnp.asarray(q, jnp.float32), jnp.asarray(bank16), 100.0, chunk_size=24)
    # f16 matmul inputs with f32 accumulation: within 5e-4 of float64 on the same stored values
    np.testing.assert_allclose(got, numpy_expansion(q, bank16.astype(np.float64), 100.0, np.ones(64, bool)),
                               atol=5e-4)
    assert doctest.testmod(sb).failed == 0


def test_all_masked_is_nan_inside_and_error_at_boundary():
    bank = sb.empty_bank(8, 4, dtype=jnp.float32)
    z = sb.semantic_expansion(jnp.ones((4,)), bank.embeddings, 100.0, bank.mask)
    assert np.all(np.isnan(z))
    with pytest.raises(ValueError, match="empty"):
        sb.retrieve_goal(bank, np.ones(4), 100.0)


def test_nearest_neighbour_and_retrieve_goal():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(30, 8)).astype(np.float32)
    bank = sb.build_support_bank(x, threshold=0.99, capacity=40, dtype=np.float32)
    q = rng.normal(size=(6, 8)).astype(np.float32)
    mem = bank.members
    cos = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ mem.T
    np.testing.assert_allclose(sb.retrieve_goal(bank, q, 100.0, nearest=True), mem[cos.argmax(1)], atol=1e-6)
    nn = sb.nearest_neighbour(jnp.asarray(q), bank.embeddings, bank.mask)
    np.testing.assert_allclose(nn, mem[cos.argmax(1)], atol=1e-6)
    z = np.asarray(sb.retrieve_goal(bank, q, 30.0, chunk_size=16))
    want = numpy_expansion(q, mem, 30.0, np.ones(len(mem), bool))
    np.testing.assert_allclose(z, want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-5)
    with pytest.raises(AssertionError, match=r"retrieve_goal: query must be \(\.\.\., 8\)"):
        sb.retrieve_goal(bank, np.ones((2, 5)), 100.0)
    with pytest.raises(ValueError, match="non-finite"):
        sb.retrieve_goal(bank, np.full((8,), np.inf), 100.0)
    with pytest.raises(ValueError, match="chunk_size = 0"):
        sb.retrieve_goal(bank, q, 100.0, chunk_size=0)


def test_file_round_trip_and_checks(tmp_path):
    bank = sb.build_support_bank(clustered(200, 8, seed=5), capacity=300, clip_id="RN50/random")
    path = str(tmp_path / sb.SUPPORT_BANK_FILE)
    sb.save_support_bank(bank, path)
    back = sb.load_support_bank(path, clip_id="RN50/random")
    assert back.capacity == 300 and back.threshold == bank.threshold and back.clip_id == "RN50/random"
    chex.assert_type(back.embeddings, jnp.float16)
    np.testing.assert_array_equal(back.embeddings, bank.embeddings)
    np.testing.assert_array_equal(back.mask, bank.mask)

    with pytest.raises(ValueError, match="'RN50/random'.*'ViT-B-32/openai'"):
        sb.load_support_bank(path, clip_id="ViT-B-32/openai")
    with pytest.raises(ValueError, match="does not exist"):
        sb.load_support_bank(str(tmp_path / "none.npz"))

    raw = open(path, "rb").read()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="unreadable or incomplete"):
        sb.load_support_bank(str(cut))

    with np.load(path) as f:
        fields = dict(f)
    fields["members"] = fields["members"].copy()
    fields["members"][3, 2] += 1.0
    np.savez(tmp_path / "tampered.npz", **fields)
    with pytest.raises(ValueError, match="corrupt"):
        sb.load_support_bank(str(tmp_path / "tampered.npz"))


def test_benchmark_runs_small():
    rows = sb.benchmark(num_bank=500, dim=16, batch_sizes=(3,), chunk_size=128, repeats=1)
    assert rows[0]["batch"] == 3 and rows[0]["queries_per_s"] > 0 and rows[0]["bank_gb_per_s"] > 0


# ----------------------------------------------------------------------------------------------
# Text queries (psljax/text_queries.py): the fallback parser and the query arithmetic.

from psljax import text_queries as tq  # noqa: E402


@pytest.mark.parametrize("text,want", [
    ("a beige leather sofa", [(("beige", "leather"), "sofa")]),
    ("a small red plastic chair", [(("small", "red", "plastic"), "chair")]),
    ("The plant made of the black pot and grayish-white branches, near four white chairs.",
     [((), "plant"), (("black",), "pot"), (("grayish-white",), "branches"), (("white",), "chairs")]),
    ("A large navy fabric bed with two soft pillows", [(("large", "navy", "fabric"), "bed"),
                                                      (("soft",), "pillows")]),
])
def test_rule_parser_bindings(text, want):
    assert tq.attribute_bindings(text, tagger="rules") == want


def test_text_queries_doc_example():
    assert doctest.testmod(tq).failed == 0


def test_bindings_text_and_prompts():
    assert tq.bindings_text("It is a beige leather sofa with wooden legs.", "rules") == \
        "beige leather sofa, wooden legs"
    assert tq.bindings_text("is of", "rules") == "is of"
    assert tq.object_prompt("tv_monitor") == "tv monitor"
    assert tq.object_prompt("tv_monitor", "Find a {object}.") == "Find a tv monitor."
    with pytest.raises(ValueError, match="placeholder"):
        tq.object_prompt("bed", "Find a thing.")
    with pytest.raises(ValueError, match="tagger"):
        tq.pos_tag(["a"], tagger="spacy")
    assert tq.tagger_name() in ("nltk", "rules")


def test_bank_from_goal_store():
    from psljax import goal_store as gs

    rng = np.random.default_rng(7)
    settings = gs.StoreSettings(clip_id="tiny/random-seed0", temperature=100.0, gvs=False)
    emb = rng.normal(size=(2, 3, 4, 6))
    emb = (emb / np.linalg.norm(emb, axis=-1, keepdims=True)).astype(np.float16)
    z = np.zeros((2, 3, 4), np.float32)
    store = gs.GoalViewStore(embeddings=emb, yaw=z, pitch=z, entropy=z, goal_xy=np.zeros((2, 3, 2), np.float32),
                             house_seeds=np.arange(2), settings=settings)
    bank = sb.support_bank_from_store(store, threshold=0.5, capacity=100, dtype=np.float32)
    joined = sequential_bank(emb.reshape(-1, 6).astype(np.float32), 0.5, 100, np.float32)
    assert bank.clip_id == "tiny/random-seed0" and int(bank.count) == len(joined)
    np.testing.assert_allclose(bank.members, emb.reshape(-1, 6)[joined], atol=2e-3)
