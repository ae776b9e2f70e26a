#!/usr/bin/env bash
# Simulates a training fleet in batches and keeps only its rasterized training frames, so
# that a fleet much larger than the disk can train a model: each batch's logs (about 100 MB
# each) are simulated, their train and val splits rasterized into one frames file (about
# 4 MB per log), and the logs deleted before the next batch.
#
#   scripts/frames-fleet.sh OUT KIND NETWORKS LOGS SEED [BATCHES [SIM-ARGS...]]
#
# writes OUT/KIND-sSEED.frames, OUT/KIND-s(SEED+1).frames, ... (BATCHES of them, default 1),
# each from `sdvsearch sim --network KIND --networks NETWORKS --logs LOGS --seed S
# --only-splits train,val SIM-ARGS`. Batches already in OUT are kept. The test split of
# every batch is never simulated: for a generated KIND it is on the test networks (variant
# v % 5 == 4), which a model must never train on. A named real network is one network, in
# the split `--split` gives (SIM-ARGS `--split train` to train on it). `sdvsearch train
# --logs OUT ...` then trains on every frames file in OUT. KIND may be a network file
# (scripts/real-networks.sh); its frames files are named by the file's stem.
#
# With NOISE_OUT set, each batch is also rasterized with sensor noise (NOISE_ARGS, default
# `--noise-range 0.05 --noise-dropout 0.2 --noise-timing 5`, and `--noise-seed S`) into
# NOISE_OUT/KIND-sS.frames: the same frames as a real sensor would give them.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 5 ]; then
    sed -n '2,20p' "$0" >&2
    exit 2
fi
OUT="$1" KIND="$2" NETWORKS="$3" LOGS="$4" SEED="$5" BATCHES="${6:-1}"
shift $(($# < 6 ? 5 : 6))
# SDVSEARCH_BIN: a built binary to use instead of building one (a long job that must not
# pick up a tree being edited).
BIN="${SDVSEARCH_BIN:-}"
if [ -z "$BIN" ]; then
    cargo build --release --locked --quiet
    BIN="${CARGO_TARGET_DIR:-target}/release/sdvsearch"
fi
export PATH="$(python3 -c 'import sysconfig; print(sysconfig.get_path("scripts"))'):$PATH"
mkdir -p "$OUT"
name="$(basename "$KIND")"
name="${name%%.*}"
NOISE_ARGS="${NOISE_ARGS:---noise-range 0.05 --noise-dropout 0.2 --noise-timing 5}"
[ -n "${NOISE_OUT:-}" ] && mkdir -p "$NOISE_OUT"
for ((b = 0; b < BATCHES; b++)); do
    s=$((SEED + b))
    frames="$OUT/$name-s$s.frames"
    noisy="${NOISE_OUT:+$NOISE_OUT/$name-s$s.frames}"
    [ -f "$frames" ] && { [ -z "$noisy" ] || [ -f "$noisy" ]; } && continue
    logs="$OUT/.logs-$name-s$s"
    rm -rf "$logs"
    # Exit status 2: some logs failed (each named above); the batch keeps the others.
    rc=0
    "$BIN" sim --network "$KIND" --networks "$NETWORKS" --logs "$LOGS" --seed "$s" --out "$logs" \
        --only-splits train,val "$@" || rc=$?
    [ "$rc" -eq 0 ] || [ "$rc" -eq 2 ] || exit "$rc"
    if [ -z "$(find "$logs" -name '*.mcap' -print -quit)" ]; then
        echo "batch $name-s$s: no log was simulated; skipped" >&2
        rm -rf "$logs"
        continue
    fi
    [ -f "$frames" ] || "$BIN" rasterize --logs "$logs/train" "$logs/val" --out "$frames"
    if [ -n "$noisy" ] && [ ! -f "$noisy" ]; then
        # shellcheck disable=SC2086
        "$BIN" rasterize --logs "$logs/train" "$logs/val" --out "$noisy" $NOISE_ARGS --noise-seed "$s"
    fi
    rm -rf "$logs"
done
