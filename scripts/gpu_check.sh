#!/usr/bin/env bash
# The GPU check of the Cosmos-Predict2-2B path (issue 26): the cosmos2b rows of `scvc bench` on one GPU, sized to
# finish well inside ten minutes (the command is stopped at 590 s). Run it from the repository root after
# installing the package with a CUDA build of torch and the cosmos extra:
#
#   scripts/gpu_check.sh [OUT_DIR] [more scvc bench options, e.g. --cosmos2b-batch 4]
#
# It writes OUT_DIR/cosmos2b.md (the table) and OUT_DIR/cosmos2b.json (the same rows); OUT_DIR defaults to
# runs/gpu_check/. Without a CUDA device it stops at once with one line saying so (exit code 2). What each row measures:
# the docstring of scvc_lightning/benchmarks/cosmos2b.py; docs/cosmos.md, "On a GPU".
set -euo pipefail

out="${1:-runs/gpu_check}"
if [ "$#" -gt 0 ]; then shift; fi
mkdir -p "$out"
timeout 590 scvc bench --device cuda --only cosmos2b --out "$out/cosmos2b.md" --json "$out/cosmos2b.json" "$@"
