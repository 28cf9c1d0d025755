"""Table 4 of the paper as override sets on a PSL config: SPM (agent), GVS (goal view selection),
PRR (perspective reward relaxation: extra pitch circles and the yaw-only reward)."""
SPM_OFF = {"agent.kind": "zson"}
GVS_OFF = {"store.gvs": False}
PRR_OFF = {"store.pitches_deg": (0.0,), "env.reward_type": "zson"}

ABLATIONS = {
    "": {},                                        # SPM + GVS + PRR: PSL
    "zson": {**SPM_OFF, **GVS_OFF, **PRR_OFF},     # none: the ZSON baseline
    "spm": {**GVS_OFF, **PRR_OFF},
    "gvs": {**SPM_OFF, **PRR_OFF},
    "spm_gvs": {**PRR_OFF},
}


def apply_ablation(config, row: str):
    """config with Table 4 row `row` applied (name suffixed); unknown rows are an error listing them."""
    if row not in ABLATIONS:
        raise ValueError(f"unknown ablation row {row!r}: one of {sorted(ABLATIONS)}")
    for key, value in ABLATIONS[row].items():
        section, field = key.split(".")
        config[section][field] = value
    if row:
        config.name = f"{config.name}-{row}"
    return config
