"""The simulated world: procedural houses, MJX motion and collision, the JAX ray caster,
geodesics, rewards, metrics and episodes. Never imports `psljax` (the method)."""
import contextlib as _contextlib
import io as _io

# Importing mjx (here or through brax) prints two lines on stdout when its optional warp backend is
# absent, as it is everywhere we run; import it once, quietly, and pass on anything else it prints.
with _contextlib.redirect_stdout(_io.StringIO()) as _out:
    import mujoco.mjx  # noqa: F401
print("".join(line for line in _out.getvalue().splitlines(True) if "import warp" not in line
              and "import mujoco_warp" not in line), end="")
