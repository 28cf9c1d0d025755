"""The PSL method: CLIP in JAX, the goal-view store, the support bank, networks, the policy, PPO,
evaluation.

`psljax.load_policy(run_dir, step="latest")` and `psljax.make_policy(agent_cfg, clip_fn)` are
`psljax.policy`'s, imported on first use (importing the package stays light)."""


def __getattr__(name: str):
    if name in ("load_policy", "make_policy"):
        from psljax import policy
        return getattr(policy, name)
    raise AttributeError(f"module 'psljax' has no attribute {name!r}")
