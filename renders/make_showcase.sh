#!/usr/bin/env bash
# Regenerate the version-controlled showcase: renders/showcase/landing.mp4 (a short 854x480 clip of
# the tracking flight, ~2 MB) and renders/showcase/landing_poster.png (the README image).
# Usage: renders/make_showcase.sh   (needs `starship-mj` on PATH, i.e. the package installed)
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
starship-mj solve --out "$work" --no-plots
starship-mj render "$work" --mode tracking --width 854 --height 480 --fps 30 \
  --out renders/showcase/landing.mp4
rm -f renders/showcase/landing_render.json
ls -l renders/showcase
