#!/usr/bin/env bash
# Prints the crates that the test build (`cargo test --release`: the toolkit with its
# dev-dependencies) and the wheel's build (`pip install ./python`: the bindings) compile
# with different features, one line each, and exits 1; prints nothing and exits 0 when
# the two agree. Every such crate, and everything above it, is compiled twice in CI.
# After a dependency update, re-align by adding the missing features to the pins in
# Cargo.toml (dev- and build-dependencies) or python/Cargo.toml (docs/architecture.md,
# "One build for the tests and the wheel").
set -euo pipefail
cd "$(dirname "$0")/.."
features() {
    # One line per crate version: "name@version feature,feature,…".
    cargo tree -q -p "$1" -e "$2" -f '{p} [{f}]' --prefix none |
        sed -E 's/ \((\*|proc-macro)\)//g; s/ \([^)]*\)//' |
        sed -E 's/^([^ ]+) v([^ ]+) \[(.*)\]$/\1@\2 \3/' | sort -u
}
tests=$(features spectral-design normal,build,dev)
wheel=$(features spectral-design-python normal,build)
TESTS="$tests" WHEEL="$wheel" python3 -c '
import os, sys
def parse(text):
    out = {}
    for line in text.splitlines():
        name, _, feats = line.partition(" ")
        out[name] = set(filter(None, feats.split(",")))
    return out
tests, wheel = parse(os.environ["TESTS"]), parse(os.environ["WHEEL"])
differ = [n for n in sorted(tests.keys() & wheel.keys()) if tests[n] != wheel[n]]
for n in differ:
    print(f"{n}: tests only {sorted(tests[n] - wheel[n])}, wheel only {sorted(wheel[n] - tests[n])}")
sys.exit(1 if differ else 0)
'
