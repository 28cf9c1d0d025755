"""Files a user keeps (reports, datasets, configs) are replaced whole or not at all: written to a
temporary file beside the target, then renamed over it, so a crash or a bad input never leaves
a truncated or emptied result."""
from __future__ import annotations

import contextlib
import os
import tempfile


@contextlib.contextmanager
def replacing(path: str, mode: str = "w", **kwargs):
    """open() a temporary file beside `path`; on a clean exit it is renamed to `path`, on an
    error it is removed and `path` is left as it was. Parent folders are created."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path: str, text: str) -> None:
    """Replace `path` with `text` atomically (`replacing`)."""
    with replacing(path) as f:
        f.write(text)


def check_writable(folder: str) -> None:
    """OSError naming `folder` unless it exists (or can be made) and a file can be created in it;
    cheap, for a check before anything expensive runs. Creates at most the folder."""
    os.makedirs(folder, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass
