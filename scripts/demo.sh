#!/usr/bin/env bash
# The README's main job: set up if needed, start the local stack (embedded Zenoh router +
# the four services as processes), check every service's health and the link speed.
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo_root/scripts/setup.sh"
cd "$repo_root"
lensdff stack up "$@"
lensdff health
lensdff ping planner --size 1MB --count 20
echo "The stack keeps running; stop it with: .venv/bin/lensdff stack down"
