"""The paper's Table 4 rows (configs/ablations.py) differ only in what the table says they differ
in, and GVS selects from as many candidate views with PRR as without."""
import pytest

from configs import default, navigator, psl
from configs.ablations import ABLATIONS
from psljax import goal_store as gs
from psljax.recipes import flat_keys


def flat(config):
    out = {}
    for key in flat_keys(config):
        node = config
        for part in key.split("."):
            node = node[part]
        out[key] = node
    return out


@pytest.mark.parametrize("recipe,candidates_kept", [(psl, (36, 10)), (navigator, (24, 4)), (default, (24, 4))])
@pytest.mark.parametrize("row", sorted(ABLATIONS))
def test_table4_row(row, recipe, candidates_kept):
    full, c = flat(recipe.get_config()), flat(recipe.get_config(row))
    changed = {k for k in full if full[k] != c[k]} - {"name"}
    spm, gvs, prr = c["agent.kind"] == "psl", c["store.gvs"], len(c["store.pitches_deg"]) > 1
    want = ({"agent.kind"} if not spm else set()) | ({"store.gvs"} if not gvs else set()) \
        | ({"store.pitches_deg", "env.reward_type"} if not prr else set()) \
        | ({"store.num_yaws"} if gvs and not prr else set())
    assert changed == want, (row, changed)
    assert prr == (c["env.reward_type"] == "psl")  # the yaw-only reward goes with the pitch circles
    settings = gs.StoreSettings(clip_id="any", temperature=100.0, num_yaws=c["store.num_yaws"],
                                pitches_deg=c["store.pitches_deg"], num_keep=c["store.num_keep"], gvs=gvs)
    candidates = settings.candidate_views()[0].size
    if gvs:  # as many kept of as many rendered, with PRR (yaws x 3 pitches) or without (3 x the yaws at pitch 0)
        assert (candidates, settings.views_kept) == candidates_kept
    else:    # ZSON's 4 views, all kept
        assert (candidates, settings.views_kept) == (4, 4)


def test_the_row_the_paper_quotes_is_there():
    c = psl.get_config("gvs_prr")  # GVS + PRR without SPM
    assert c.agent.kind == "zson" and c.store.gvs and len(c.store.pitches_deg) == 3 and c.name == "psl-gvs_prr"
