"""The PSL method: CLIP in JAX, the goal-view store, the support bank, networks, PPO, evaluation."""
