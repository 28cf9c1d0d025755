"""The command-line boundary shared by every CLI: an expected error (bad input, a missing,
damaged or unwritable file) ends the command with one line `error: ...` on stderr and exit code
2; anything else is a bug and keeps its traceback."""
from __future__ import annotations

import functools
import sys

EXPECTED = (ValueError, OSError)


def one_line(err: BaseException) -> str:
    """The error's message on one line; an OSError from the system names its file."""
    if isinstance(err, OSError) and err.filename is not None and err.strerror:
        return f"{err.filename}: {err.strerror}"
    return " ".join(str(err).split())


def cli(main):
    """Decorate a CLI's `main(argv=None)`: EXPECTED errors print `error: <message>` and exit 2."""
    @functools.wraps(main)
    def run(argv=None):
        try:
            return main(argv)
        except EXPECTED as err:
            print(f"error: {one_line(err)}", file=sys.stderr)
            raise SystemExit(2) from None
    return run
