"""``python -m pi_thimble.cli ...``: the same as the ``pi-thimble`` console script."""

from __future__ import annotations

import sys

from pi_thimble.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
