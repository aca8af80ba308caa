#!/usr/bin/env bash
# The main job on built-in data, end to end, in the project's own environment (created on first use):
#   1. synthesise a marker training sequence and a 60-view scan of the paper's beer keg (simulated Xtion),
#   2. build the marker map, then scan the object into a model database (register, fuse, track, mesh),
#   3. plan pinch and envelope grasps for it (on the mesh decimated to 20k faces, as the planner is benchmarked),
#   4. show what the database holds.
# Outputs go to ${1:-out/demo}; a rerun recording of the scan is saved as scan.rrd there.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/scripts/setup_env.sh"
out="${1:-$repo/out/demo}"
object="${VELVET_DEMO_OBJECT:-keg}"
mkdir -p "$out"
set -x
velvet synth markers --out "$out/markers" --seed 1 --force
velvet markers "$out/markers" --out "$out/map.json"
velvet synth scan --object "$object" --markers-from "$out/markers" --out "$out/scan" --seed 2 --force
velvet scan "$out/scan" --name "$object" --db "$out/velvet.db" --map "$out/map.json" \
    --mesh-out "$out/$object.ply" --target-faces 20000 --replace --rerun "$out/scan.rrd"
velvet plan --db "$out/velvet.db" --object "$object" --flavor mixed --count 100 --seed 0
velvet db show --db "$out/velvet.db" "$object"
