"""Test set-up shared by the whole suite: offline hubs, JAX's persistent compilation cache, and a
helper that damages a checkpoint."""
import glob
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

_CACHE = os.environ.get("PSLJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def damage_checkpoint(run_dir, step: int, item: str) -> None:
    """Overwrite every data file of item `item` (state or meta) of checkpoint `step` with garbage."""
    for path in glob.glob(os.path.join(str(run_dir), "checkpoints", str(step), item, "**", "*"), recursive=True):
        if os.path.isfile(path) and not path.endswith("commit_success.txt"):
            with open(path, "wb") as f:
                f.write(b"garbage")
