#!/usr/bin/env bash
# Unpacks the vendored RustSec advisory database (.ci/advisory-db.md) where
# deny.toml's db-path and cargo-deny's name for the default URL put it, as a
# git repository whose one commit carries the snapshot's date.
set -euo pipefail
cd "$(dirname "$0")/.."
snapshot_commit=bf5c0d245a92671908518d7e765914d437954ed6
snapshot_date=2026-08-21T08:28:40+02:00
db=target/advisory-db/advisory-db-3157b0e258782691
rm -rf "$db"
mkdir -p "$db"
tar -xzf .ci/advisory-db.tar.gz -C "$db"
git -C "$db" init -q
git -C "$db" add -A
GIT_AUTHOR_DATE=$snapshot_date GIT_COMMITTER_DATE=$snapshot_date \
    git -C "$db" -c user.name=freeformd-ci -c user.email=ci@localhost \
    commit -q -m "rustsec/advisory-db $snapshot_commit"
age_days=$(( ( $(date +%s) - $(date -d "$snapshot_date" +%s) ) / 86400 ))
echo "advisory database: rustsec/advisory-db ${snapshot_commit:0:7} of ${snapshot_date%%T*} ($age_days days old)"
