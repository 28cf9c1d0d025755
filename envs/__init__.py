"""The simulated world: procedural houses, MJX motion and collision, the JAX ray caster,
geodesics, rewards, metrics and episodes. Never imports `psljax` (the method)."""
