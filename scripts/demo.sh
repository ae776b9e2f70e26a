#!/usr/bin/env bash
# The main job end to end on the embedded default: install SUMO, simulate a small fleet on
# generated networks, index it with the built-in learned tagger, run a few saved scenario
# queries (printing their hits), and measure tagging and retrieval on the held-out split
# (retrieval also with the track tagger on the ground truth of the actors the LiDAR saw, the
# upper bound).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/install-deps.sh >/dev/null
export PATH="$(python3 -c 'import sysconfig; print(sysconfig.get_path("scripts"))'):$PATH"
OUT="${OUT:-out/demo}"
INDEX="${INDEX:-$OUT/index}"
cargo build --release --locked --quiet
BIN="${CARGO_TARGET_DIR:-target}/release/sdvsearch"
rm -rf "$OUT"
"$BIN" sim --network grid --logs 10 --networks 5 --seconds 15 --out "$OUT/logs"
"$BIN" stats "$OUT/logs"
"$BIN" index build --logs "$OUT/logs" --index "$INDEX"
"$BIN" index stats --index "$INDEX"
# A few saved scenario queries (queries/*.toml) and one written by hand. Exit code 1 only
# means "no hits", so keep going.
for q in pedestrian-crosswalk-front gridlock-4way-front braking-for-lead lane-change-front; do
    echo
    echo "== sdvsearch --saved $q"
    "$BIN" --saved "$q" --index "$INDEX" --limit 5 || [ $? -eq 1 ]
done
echo
echo '== sdvsearch "braking_for AND intersection"'
"$BIN" "braking_for AND intersection" --index "$INDEX" --limit 5 || [ $? -eq 1 ]
echo
echo "== retrieval with the learned tagger (the index above)"
"$BIN" eval-queries --logs "$OUT/logs/test" --index "$INDEX"
echo
echo "== retrieval with the track tagger on the observed ground-truth tracks (upper bound)"
"$BIN" index build --logs "$OUT/logs" --index "$OUT/index-track" --tagger track-observed >/dev/null
"$BIN" eval-queries --logs "$OUT/logs/test" --index "$OUT/index-track"
echo
echo "== scene tagging of the learned tagger on the held-out split"
"$BIN" eval --logs "$OUT/logs/test" --train-logs "$OUT/logs/train" --frame-stride 5
echo
# The hits of one query as an HTML page with pictures (open $OUT/report/index.html).
"$BIN" --saved pedestrian-crosswalk-front --index "$INDEX" --limit 10 --report "$OUT/report" >/dev/null || [ $? -eq 1 ]
