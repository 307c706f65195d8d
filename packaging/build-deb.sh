#!/usr/bin/env bash
# Builds the freeformd and freeformd-sim Debian packages with cargo-deb
# (`cargo install --locked cargo-deb --version 3.8.0`): the binaries, then
# the man pages and completions from their clap definitions into
# target/generated/, then `cargo deb --no-build` of each. Prints
# freeformd-sim's .deb path, then freeformd's on the last line.
#   --release (default): the release profile, for shipping;
#   --dev: the binaries `cargo run` and `cargo test` already built (CI:
#          no second optimised build of the whole dependency tree; the dev
#          profile is optimised, and the test profile is the dev profile,
#          see Cargo.toml).
# usage: packaging/build-deb.sh [--release | --dev]
set -euo pipefail
cd "$(dirname "$0")/.."
# --dev builds with the dev profile (what `cargo run` and `cargo test`
# built, in target/debug/, so nothing is compiled again) and packages
# target/debug/ (cargo-deb's --profile dev; it warns that dev is not for
# releases).
case "${1:---release}" in
    --release) build=release; deb_profile=release; dir=release ;;
    --dev) build=dev; deb_profile=dev; dir=debug ;;
    *) echo "usage: packaging/build-deb.sh [--release | --dev]" >&2; exit 2 ;;
esac
cargo build --profile "$build" -p freeformd -p cmm-sim --bins
gen=target/generated
rm -rf "$gen"
for bin in freeformd cmm-sim; do
    "target/$dir/$bin" generate-man "$gen/man" > /dev/null
    "target/$dir/$bin" generate-completions "$gen/completions" > /dev/null
done
# freeformd-sim (cmm-sim) first, on its own line; freeformd's on the last.
for pkg in cmm-sim freeformd; do
    out=$(cargo deb -p "$pkg" --no-build --profile "$deb_profile" --fast --strip 2>&1) || { echo "$out" >&2; exit 1; }
    deb=$(printf '%s\n' "$out" | grep '\.deb$' | tail -1)
    [ -f "$deb" ] || { echo "$out" >&2; echo "cargo deb made no package of $pkg" >&2; exit 1; }
    echo "$deb"
done
