"""Table 4 of the paper as override sets on a PSL config: SPM (agent), GVS (goal view selection),
PRR (perspective reward relaxation: extra pitch circles and the yaw-only reward).

Rows with GVS but without PRR render their candidates at pitch 0 only, so they get as many yaws
as the config's PRR circles hold views together and keep as many: at paper scale 12 yaws x 3
pitches become 36 yaws at pitch 0, 10 kept (the navigator: 8 x 3 become 24, 4 kept), so GVS
selects from as many candidates in both and the rows differ only in the pitch. PRR-off rows
use the 'zson' reward, which measures the angle with the body rotation as habitat's AngleToGoal
does, so that they differ from PRR only in the pitch term. Rows without GVS render ZSON's 4 views.
"""
SPM_OFF = {"agent.kind": "zson"}
GVS_OFF = {"store.gvs": False}
PRR_OFF = {"store.pitches_deg": (0.0,), "env.reward_type": "zson"}

ABLATIONS = {
    "": {},                                                   # SPM + GVS + PRR: PSL
    "zson": {**SPM_OFF, **GVS_OFF, **PRR_OFF},                # none: the ZSON baseline
    "spm": {**GVS_OFF, **PRR_OFF},
    "gvs": {**SPM_OFF, **PRR_OFF},                            # + as many candidates (apply_ablation)
    "spm_gvs": {**PRR_OFF},                                   # + as many candidates
    "gvs_prr": {**SPM_OFF},                                   # the row the paper's text quotes
}


def apply_ablation(config, row: str):
    """config with Table 4 row `row` applied (name suffixed); unknown rows are an error listing them.
    A row with GVS and without PRR gets num_yaws x len(pitches_deg) of the config's yaws at pitch 0."""
    if row not in ABLATIONS:
        raise ValueError(f"unknown ablation row {row!r}: one of {sorted(ABLATIONS)}")
    overrides = dict(ABLATIONS[row])
    if overrides.get("store.gvs", config.store.gvs) and overrides.get("env.reward_type") == "zson":
        overrides["store.num_yaws"] = config.store.num_yaws * len(config.store.pitches_deg)
    config.update_from_flattened_dict(overrides)
    if row:
        config.name = f"{config.name}-{row}"
    return config
