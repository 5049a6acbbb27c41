"""``python -m semvps.cli``: the ``semvps`` command."""

import sys

from . import app

if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
