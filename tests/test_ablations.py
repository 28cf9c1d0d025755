"""The paper's Table 4 rows (configs/ablations.py) differ only in what the table says they differ
in, and GVS selects from as many candidate views with PRR as without."""
import pytest

from configs.ablations import ABLATIONS
from configs.psl import get_config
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


@pytest.mark.parametrize("row", sorted(ABLATIONS))
def test_table4_row(row):
    psl, c = flat(get_config()), flat(get_config(row))
    changed = {k for k in psl if psl[k] != c[k]} - {"name"}
    spm, gvs, prr = c["agent.kind"] == "psl", c["store.gvs"], len(c["store.pitches_deg"]) > 1
    want = ({"agent.kind"} if not spm else set()) | ({"store.gvs"} if not gvs else set()) \
        | ({"store.pitches_deg", "env.reward_type"} if not prr else set()) \
        | ({"store.num_yaws"} if gvs and not prr else set())
    assert changed == want, (row, changed)
    assert prr == (c["env.reward_type"] == "psl")  # the yaw-only reward goes with the pitch circles
    settings = gs.StoreSettings(clip_id="any", temperature=100.0, num_yaws=c["store.num_yaws"],
                                pitches_deg=c["store.pitches_deg"], num_keep=c["store.num_keep"], gvs=gvs)
    candidates = settings.candidate_views()[0].size
    if gvs:  # 10 kept of 36 rendered, with PRR (12 yaws x 3 pitches) or without (36 yaws at pitch 0)
        assert (candidates, settings.views_kept) == (36, 10)
    else:    # ZSON's 4 views, all kept
        assert (candidates, settings.views_kept) == (4, 4)


def test_the_row_the_paper_quotes_is_there():
    c = get_config("gvs_prr")  # GVS + PRR without SPM
    assert c.agent.kind == "zson" and c.store.gvs and len(c.store.pitches_deg) == 3 and c.name == "psl-gvs_prr"
