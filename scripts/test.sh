#!/usr/bin/env bash
# Runs the whole test suite (unit, integration with real SUMO runs, and doc tests).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install-deps.sh >/dev/null
export PATH="$(python3 -c 'import sysconfig; print(sysconfig.get_path("scripts"))'):$PATH"
cargo test --locked "$@"
