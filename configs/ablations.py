"""Table 4 of the paper as override sets on a PSL config: SPM (agent), GVS (goal view selection),
PRR (perspective reward relaxation: extra pitch circles and the yaw-only reward).

Rows with GVS but without PRR render their candidates at pitch 0 only, so they get as many yaws
as PRR's circles hold views together (12 yaws x 3 pitches = 36 yaws at pitch 0) and keep the same
10: GVS then selects 10 of 36 views in both, and the rows differ only in the pitch. PRR-off rows
use the 'zson' reward, which measures the angle with the body rotation as habitat's AngleToGoal
does, so that they differ from PRR only in the pitch term. Rows without GVS render ZSON's 4 views.
"""
from psljax.goal_store import NUM_YAWS, PRR_PITCHES_DEG

SPM_OFF = {"agent.kind": "zson"}
GVS_OFF = {"store.gvs": False}
PRR_OFF = {"store.pitches_deg": (0.0,), "env.reward_type": "zson"}
SAME_CANDIDATES = {"store.num_yaws": NUM_YAWS * len(PRR_PITCHES_DEG)}  # GVS without PRR

ABLATIONS = {
    "": {},                                                   # SPM + GVS + PRR: PSL
    "zson": {**SPM_OFF, **GVS_OFF, **PRR_OFF},                # none: the ZSON baseline
    "spm": {**GVS_OFF, **PRR_OFF},
    "gvs": {**SPM_OFF, **PRR_OFF, **SAME_CANDIDATES},
    "spm_gvs": {**PRR_OFF, **SAME_CANDIDATES},
    "gvs_prr": {**SPM_OFF},                                   # the row the paper's text quotes
}


def apply_ablation(config, row: str):
    """config with Table 4 row `row` applied (name suffixed); unknown rows are an error listing them."""
    if row not in ABLATIONS:
        raise ValueError(f"unknown ablation row {row!r}: one of {sorted(ABLATIONS)}")
    config.update_from_flattened_dict(ABLATIONS[row])
    if row:
        config.name = f"{config.name}-{row}"
    return config
