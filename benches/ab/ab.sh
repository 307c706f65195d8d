#!/bin/bash
# Same-day A/B of two freeformd binaries on the 1000x1000 case of
# benches/process.rs: alternating runs on one scan file, wall time and
# peak RSS per run (docs/benchmarks.md, "Issue 12's budget").
#   benches/ab/ab.sh BEFORE_BIN AFTER_BIN ROUNDS
set -u
here=$(dirname "$0")
scan=${SCAN:-/tmp/freeformd-ab-1000x1000.csv}
[ -f "$scan" ] || python3 "$here/scan_1000x1000.py" "$scan"
for r in $(seq 1 "$3"); do
  for b in "$1" "$2"; do
    out=$(mktemp -d /tmp/freeformd-ab.XXXX)
    /usr/bin/time -f "%e s %M KiB" -o "$out/time" "$b" process "$scan" --out "$out/r" \
      --control-points 40,40 --cutoff 0.25 --cutoff 0.8 --cutoff 2.5 > /dev/null 2> "$out/err" \
      || { echo "$b failed:"; tail -3 "$out/err"; }
    echo "round $r $b: $(cat "$out/time")"
    rm -rf "$out"
  done
done
