#!/usr/bin/env bash
# The README's main job: set up if needed, then `lensdff run`: start the local stack
# (embedded Zenoh router + the four services as processes), record or load the demo set,
# grasp every target of the test scenes through the planner, evaluate the grasps in
# PyBullet and write the report (report/index.html, report/results.md). Extra arguments go to
# `lensdff run` (e.g. --full for every method over 3 layouts).
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo_root/scripts/setup.sh"
cd "$repo_root"
lensdff run "$@"
