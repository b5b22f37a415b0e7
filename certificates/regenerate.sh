#!/usr/bin/env bash
# Regenerate the example certificates:  bash certificates/regenerate.sh
# Each command synthesizes, verifies independently on a denser grid, proves the conditions over
# the whole parameter box (refining where the grid check fails or a proof cell stays open) and
# writes the certificate only when it is proven.
set -euo pipefail
cd "$(dirname "$0")/.."
run() { echo "+ lpvcert synthesize $*"; python3 -m lpvcert synthesize "$@" --quiet; }
run examples/example_3_2.toml --method corollary-3.1 --basis constant --grid 5 --out certificates/example_3_2.corollary-3.1.json
run examples/example_3_2.toml --method theorem-3.2 --basis constant --grid 5 --out certificates/example_3_2.theorem-3.2.json
run examples/adip.toml --method corollary-3.1 --basis constant --out certificates/adip.corollary-3.1.constant.json
run examples/adip.toml --method corollary-3.1 --basis affine --objective 5,1e4 --out certificates/adip.corollary-3.1.affine.json     # Remark 3.7 weights that favour the volume
run examples/example_7_4.toml --method theorem-7.1 --min-horizon 20 --out certificates/example_7_4.theorem-7.1.json
run examples/robot_io.toml --method theorem-5.1 --out certificates/robot_io.theorem-5.1.json
run examples/robot_io.toml --method theorem-5.1-tracking --out certificates/robot_io.theorem-5.1-tracking.json
run examples/robot_velocity.toml --method theorem-4.1 --out certificates/robot_velocity.theorem-4.1.json
