"""``python -m scvc_lightning.benchmarks``: the same command as ``scvc bench`` (options in its ``--help``)."""

from __future__ import annotations

import sys

from scvc_lightning.commands.bench import main

if __name__ == "__main__":
    sys.exit(main())
