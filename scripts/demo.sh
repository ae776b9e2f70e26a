#!/usr/bin/env bash
# The main job end to end on the embedded default: install SUMO, simulate a small fleet on
# generated networks, and inspect it.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install-deps.sh >/dev/null
export PATH="$(python3 -c 'import sysconfig; print(sysconfig.get_path("scripts"))'):$PATH"
OUT="${OUT:-out/demo}"
cargo build --release --locked --quiet
BIN="${CARGO_TARGET_DIR:-target}/release/sdvsearch"
rm -rf "$OUT"
"$BIN" sim --network grid --logs 10 --networks 5 --seconds 10 --out "$OUT"
"$BIN" stats "$OUT"
first="$(find "$OUT/test" -name '*.mcap' | sort | head -1)"
"$BIN" inspect "$first"
