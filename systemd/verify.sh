#!/usr/bin/env bash
# Verifies the unit with systemd-analyze against the freshly built binary
# (the unit's ExecStart path only exists on an installed system).
set -euo pipefail
cd "$(dirname "$0")/.."
# Any build of the binary will do: verify only needs ExecStart to exist.
bin="${1:-$PWD/target/debug/freeformd}"
[ -x "$bin" ] || cargo build --bin freeformd
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
sed "s#/usr/local/bin/freeformd#$bin#" systemd/freeformd@.service > "$dir/freeformd@ci.service"
out=$(systemd-analyze verify --man=no "$dir/freeformd@ci.service" 2>&1) || { echo "$out"; exit 1; }
if [ -n "$out" ]; then
    echo "$out"
    echo "systemd-analyze reported problems" >&2
    exit 1
fi
echo "systemd unit verified"
