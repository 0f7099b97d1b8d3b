"""``scvc liberoplus setup``: make the installed extra usable now (config + assets link) and say where things are.

Every entry point does the same on first use; this command is for a read-only install (run it once as the user
that installed the package) and for checking an install.
"""

from __future__ import annotations

import argparse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scvc liberoplus", description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("setup",), help="setup: write the config, link the assets, check wand")
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    from scvc_lightning.commands import fail
    from scvc_lightning.sim.liberoplus.installation import LiberoPlusMissingError, ensure_liberoplus
    from scvc_lightning.sim.liberoplus.tasks import catalogue

    try:
        paths = ensure_liberoplus()
    except LiberoPlusMissingError as exc:
        return fail("scvc liberoplus", exc)
    cat = catalogue()
    print(f"benchmark:  {paths.benchmark_root}\nassets:     {paths.package_assets} -> {paths.assets}\n"
          f"config:     {paths.config_dir / 'config.yaml'}\n"
          f"tasks:      {len(cat.camera_tasks())} camera tasks over {len(cat.base_tasks())} base tasks")
    return 0

