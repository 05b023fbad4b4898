#!/usr/bin/env bash
# The README's test command: set up if needed, then run the whole suite (slow tests too).
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo_root/scripts/setup.sh"
cd "$repo_root"
# pytest exits 5 when it collects nothing; any non-zero status fails the run.
exec python -m pytest "$@"
