"""The ``scvc`` tools' commands: argparse, printing and exit codes over the library modules that do the work."""
