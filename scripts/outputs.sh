#!/usr/bin/env bash
# Write the JSON outputs of check, optimize, flow and the pipeline for every file in
# targets/ into DIR, with wall-clock fields removed, so that two builds can be compared
# byte for byte (a refactor must not change behaviour):
#
#     scripts/outputs.sh /tmp/before            # on the old commit
#     scripts/outputs.sh /tmp/after             # on the new one
#     diff -r /tmp/before /tmp/after && echo identical
#
# BIN overrides the binary (default: target/release/spectral-design, built first).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: scripts/outputs.sh DIR}
bin=${BIN:-target/release/spectral-design}
if [ -z "${BIN:-}" ]; then cargo build --release --quiet; fi
mkdir -p "$out"
# Timings differ run to run; everything else must not.
strip='walk(if type == "object" then with_entries(select(.key | test("(^|_)time(_s)?$|elapsed|_ms$|seconds") | not)) else . end)'
for f in targets/*.json; do
    name=$(basename "$f" .json)
    for cmd in check optimize flow pipeline; do
        case $cmd in
            pipeline) args=("$f" --json) ;;
            *) args=("$cmd" "$f" --json) ;;
        esac
        # Exit codes 0 and 1 both carry a JSON report; record the code with it.
        set +e
        "$bin" "${args[@]}" 2>/dev/null | jq -S "$strip" > "$out/$name.$cmd.json"
        echo "${PIPESTATUS[0]}" > "$out/$name.$cmd.exit"
        set -e
    done
done
echo "wrote $(ls "$out" | wc -l) files to $out" >&2
