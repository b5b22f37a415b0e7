#!/usr/bin/env bash
# Closed-loop runs of the example certificates (run files lpvcert.run/1, attached to their
# certificates by the reports):  bash runs/regenerate.sh
set -euo pipefail
cd "$(dirname "$0")/.."
sim() { echo "+ lpvcert simulate $*"; python3 -m lpvcert simulate "$@" >/dev/null; }
sim certificates/example_3_2.corollary-3.1.json --x0 -0.05 -0.1 --steps 40 --out runs/example_3_2.corollary-3.1.run.json
sim certificates/example_3_2.theorem-3.2.json --x0 -0.05 -0.1 --steps 40 --out runs/example_3_2.theorem-3.2.run.json
sim certificates/adip.corollary-3.1.constant.json --x0 0.3 0 0 0 --steps 300 --horizon 40 --out runs/adip.corollary-3.1.constant.run.json
sim certificates/adip.corollary-3.1.affine.json --x0 0.3 0 0 0 --steps 300 --horizon 40 --out runs/adip.corollary-3.1.affine.run.json
sim certificates/example_7_4.theorem-7.1.json --x0 0.02 -0.02 --steps 40 --out runs/example_7_4.theorem-7.1.run.json
sim certificates/robot_io.theorem-5.1-tracking.json --x0 0 0 --steps 600 --horizon 25 --reference '0.5,0.5@0;-0.5,1.0@2;0.8,-0.6@4' --out runs/robot_io.theorem-5.1-tracking.run.json
sim certificates/robot_velocity.theorem-4.1.json --steps 600 --out runs/robot_velocity.theorem-4.1.run.json
