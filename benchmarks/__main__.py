"""``python -m benchmarks``: the one benchmark command (the same as ``scvc bench``; options in its ``--help``)."""

from __future__ import annotations

import sys

from scvc_lightning.bench import main

if __name__ == "__main__":
    sys.exit(main())
