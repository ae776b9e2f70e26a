#!/usr/bin/env bash
# Regenerates docs/RESULTS-generated.md: on generated networks, the learned tagger's scene tagging (`sdvsearch eval`) and the
# saved queries' retrieval with the learned and the track tagger (`sdvsearch eval-queries`)
# on the held-out split of a simulated fleet. Only generated tables and the commands that
# produced them go into it; their reading is docs/RESULTS-discussion.md, written by hand.
#
#   scripts/results.sh [DATA] [CKPTS]
#
# DATA (default out/results) holds the fleet: DATA/{grid,random,spider}/{train,val,test},
# DATA/more/{grid,random,spider}/{train,val,test} and DATA/cal, simulated here if missing
# with the seeds the shipped checkpoints were trained and calibrated on (they were also
# trained on frames files made by scripts/frames-fleet.sh, whose logs are not kept; nothing
# below reads them). CKPTS (default assets/models) holds the comparison checkpoints
# (map-only, ablation-lidar, full-at-1500, full, separate); the main model is CKPTS/generated,
# the generated-networks checkpoint those were compared with, which the built-in one
# (assets/model, continued on real cities) replaced; scripts/results-real.sh measures both
# on real cities, into docs/RESULTS.md. All are shipped calibrated; docs/RESULTS-discussion.md, "How the shipped
# checkpoints were made", has the commands that trained and calibrated them. Give DATA and
# CKPTS relative to the repository: the commands recorded in docs/RESULTS.md name them as
# given. About 20 minutes on 2 cores when every fleet has to be simulated.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${1:-out/results}"
CKPTS="${2:-assets/models}"
cargo build --release --locked --quiet
BIN="${CARGO_TARGET_DIR:-target}/release/sdvsearch"
export PATH="$(python3 -c 'import sysconfig; print(sysconfig.get_path("scripts"))'):$PATH"

seed=11
for net in grid random spider; do
    n=32
    [ "$net" = spider ] && n=24
    [ -d "$DATA/$net" ] || "$BIN" sim --network "$net" --logs "$n" --out "$DATA/$net" --seed "$seed"
    seed=$((seed + 1))
done
# A larger training fleet: traffic of its own (seeds 51, 52, 53) on 24 networks
# per kind. Its train and val splits are training logs; its test split (variants v4, v9,
# v14, v19, three of them on no other split) is never trained on.
seed=51
for net in grid random spider; do
    [ -d "$DATA/more/$net" ] || "$BIN" sim --network "$net" --logs 96 --networks 24 --out "$DATA/more/$net" --seed "$seed"
    seed=$((seed + 1))
done
# The calibration fleet (`sdvsearch calibrate` chose the shipped thresholds on it): its own
# seeds, neither training nor test logs (its networks, variants v0-v4, are theirs too: a
# generated network depends on its kind and variant only). Not read below; simulated so that the checkpoints can
# be recalibrated with the commands in docs/RESULTS-discussion.md ("Calibration").
seed=21
for net in grid random spider; do
    [ -d "$DATA/cal/$net" ] || "$BIN" sim --network "$net" --logs 8 --out "$DATA/cal/$net" --seed "$seed"
    seed=$((seed + 1))
done
TEST=("$DATA/grid/test" "$DATA/random/test" "$DATA/spider/test")
TRAIN=("$DATA/grid/train" "$DATA/grid/val" "$DATA/random/train" "$DATA/random/val" "$DATA/spider/train" "$DATA/spider/val"
    "$DATA/more/grid/train" "$DATA/more/grid/val" "$DATA/more/random/train" "$DATA/more/random/val"
    "$DATA/more/spider/train" "$DATA/more/spider/val")

# Written under DATA, not a temporary directory: eval records its own command line, --out
# included, in the page.
part="$DATA/eval-test.md"
"$BIN" eval --logs "${TEST[@]}" --train-logs "${TRAIN[@]}" --checkpoint "$CKPTS/generated" \
    --ablation "map=$CKPTS/map-only" --ablation "lidar=$CKPTS/ablation-lidar" \
    --ablation "lidar+map, same 2500 steps=$CKPTS/full-at-1500" \
    --base "$CKPTS/full" --separate "$CKPTS/separate" --out "$part"

# The same model on the larger fleet's held-out split: 48 logs, 9 of its 12 networks on no
# other split.
MORE_TEST=("$DATA/more/grid/test" "$DATA/more/random/test" "$DATA/more/spider/test")
more="$DATA/eval-more.md"
"$BIN" eval --logs "${MORE_TEST[@]}" --checkpoint "$CKPTS/generated" --out "$more"

learned="$DATA/index-learned"
track="$DATA/index-track"
rm -rf "$learned" "$track"
"$BIN" index build --logs "${TEST[@]}" --index "$learned" --checkpoint "$CKPTS/generated" >/dev/null
"$BIN" index build --logs "${TEST[@]}" --index "$track" --tagger track-observed >/dev/null
# The shipped checkpoints' model.json record the commands that trained and calibrated them
# with the trainer's absolute directories (its fleet and frames files under .../data/, its
# checkpoints under .../ckpt/), and a DATA given as an absolute path inside the repository
# would put this machine's in the page: every path is shown relative, as a reader can use
# it (the fleet as out/results, the names docs/RESULTS-discussion.md uses).
relative_paths() {
    sed -E -e "s#$PWD/##g" \
        -e 's#(^|[ (=`])/[^ `]*/data/#\1out/results/#g' \
        -e 's#(^|[ (=`])/[^ `]*/ckpt/#\1ckpt/#g'
}
{
    # The page's title, then where its reading is, then the tables.
    sed -n 1p "$part"
    echo
    echo "Generated by \`scripts/results.sh\` from a simulated fleet of generated networks (its seeds are in the"
    echo "script), for the checkpoint that was built in before the real-city training (now shipped as"
    echo "\`assets/models/generated\`): every figure below comes with the command that produced it. It and the"
    echo "built-in checkpoint on held-out real cities: [RESULTS.md](RESULTS.md). What the figures mean, why the paper's targets"
    echo "are missed and how the checkpoints were trained: [RESULTS-discussion.md](RESULTS-discussion.md)."
    sed -n '2,$p' "$part"
    echo "## The larger held-out fleet"
    echo
    echo "The model on the test split of the larger training fleet (\`more/\`, \`MORE\` in"
    echo "[RESULTS-discussion.md, \"How the shipped checkpoints were made\"](RESULTS-discussion.md#how-the-shipped-checkpoints-were-made)):"
    echo "traffic of its own on 12 networks, 9 of them (variants v9, v14, v19) on no other split. Produced by:"
    echo
    echo '```'
    echo "sdvsearch eval --logs ${MORE_TEST[*]}"
    echo '```'
    echo
    grep -m1 'held-out logs' "$more"
    echo
    awk '/^## Scene tagging, by region/{on=1; getline; next} /^## /{on=0} on' "$more"
    echo "Its map tags by where the intersections lie (the table \"Map tags by where the intersections lie\" above):"
    echo
    awk '/^## Map tags by where the intersections lie/{on=1; next} /^## /{on=0} on && /^\|/' "$more"
    echo
    echo "## Retrieval: the saved queries on the held-out split"
    echo
    echo "Balanced accuracy of each saved query's hits (log level and timestamp level) against the same"
    echo "query evaluated on the ground truth of the actors the LiDAR saw (docs/ATTRIBUTES.md, \"Observed"
    echo "actors\"), with the learned tagger and with the track tagger on those actors' tracks (the upper"
    echo "bound). Compositions are evaluated per place (GRAMMAR.md, \"Places\"), on the index and on the"
    echo "ground truth alike. The last two columns run the same query with every operand pooled over its"
    echo "region before composing (how sdvsearch read queries before per-place composition, commit e04a34b) on the same"
    echo "index, and count its hit logs and hit timestamps that the per-place ground truth does not have."
    echo "The learned tagger leaves out each log's first 1.8 s (18 of its 251 timestamps), which have no"
    echo "whole sweep history (docs/LOG_FORMAT.md, \"What the learned tagger needs\"): its ground-truth"
    echo "positives there count as misses. Produced by \`scripts/results.sh\`:"
    echo
    echo '```'
    echo "sdvsearch index build --logs ${TEST[*]} --index $learned"
    echo "sdvsearch eval-queries --logs ${TEST[*]} --index $learned"
    echo "sdvsearch index build --logs ${TEST[*]} --index $track --tagger track-observed"
    echo '```'
    echo
    echo "Learned tagger:"
    echo
    echo '```'
    for t in "${TEST[@]}"; do "$BIN" eval-queries --logs "$t" --index "$learned"; echo; done
    echo '```'
    echo
    echo "Track tagger (upper bound):"
    echo
    echo '```'
    for t in "${TEST[@]}"; do "$BIN" eval-queries --logs "$t" --index "$track"; echo; done
    echo '```'
} | relative_paths > docs/RESULTS-generated.md
if grep -nE '(^|[ (=`])/(home|root|tmp|work|mnt|data|Users)/' docs/RESULTS-generated.md >&2; then
    echo "warning: docs/RESULTS-generated.md names absolute paths (above); make them relative before committing" >&2
fi
echo "wrote docs/RESULTS-generated.md"
