#!/usr/bin/env bash
# Checks the service unit with systemd's own tools, against a built binary
# (the unit's ExecStart path only exists on an installed system):
#   1. `systemd-analyze verify`: no complaint at all; the sysusers.d and
#      tmpfiles.d files applied to an empty root;
#   2. `systemd-analyze security`: the exposure must be 3.0 ("OK") or
#      below; the figure is printed (docs/install.md quotes it);
#   3. the daemon on the simulated demo under the unit's system call filter
#      (systemd/seccomp-run.py; systemd-run where systemd is PID 1 instead
#      would need a booted systemd, which the CI machine may not have) and
#      its umask: one result, group-readable and not world-readable.
# usage: systemd/verify.sh [BINARY] [UNIT]
set -euo pipefail
cd "$(dirname "$0")/.."
# Any build of the binary will do: verify only needs ExecStart to exist.
bin="${1:-$PWD/target/debug/freeformd}"
unit_src="${2:-systemd/freeformd@.service}"
[ -x "$bin" ] || cargo build --bin freeformd
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
unit="$dir/freeformd@ci.service"
sed "s#^ExecStart=/usr/bin/freeformd#ExecStart=$bin#" "$unit_src" > "$unit"
out=$(systemd-analyze verify --man=no "$unit" 2>&1) || { echo "$out"; exit 1; }
if [ -n "$out" ]; then
    echo "$out"
    echo "systemd-analyze reported problems" >&2
    exit 1
fi
echo "systemd unit verified"

# The sysusers.d and tmpfiles.d files, applied to an empty root: a freeformd
# user and group, the user in dialout, /var/lib/freeformd 0750 its own.
root="$dir/root"
mkdir -p "$root/etc" "$root/usr/lib/sysusers.d" "$root/usr/lib/tmpfiles.d"
printf 'root:x:0:\ndialout:x:20:\n' > "$root/etc/group"
printf 'root:x:0:0:root:/root:/bin/sh\n' > "$root/etc/passwd"
cp systemd/freeformd.sysusers "$root/usr/lib/sysusers.d/freeformd.conf"
cp systemd/freeformd.tmpfiles "$root/usr/lib/tmpfiles.d/freeformd.conf"
systemd-sysusers --root="$root" freeformd.conf 2>/dev/null
systemd-tmpfiles --root="$root" --create freeformd.conf
uid=$(awk -F: '$1 == "freeformd" { print $3 }' "$root/etc/passwd")
grep -q '^dialout:x:20:freeformd$' "$root/etc/group" && [ -n "$uid" ] \
    && [ "$(stat -c '%a %u' "$root/var/lib/freeformd")" = "750 $uid" ] || {
    cat "$root/etc/passwd" "$root/etc/group"
    echo "sysusers/tmpfiles: no freeformd user in dialout owning /var/lib/freeformd 0750" >&2
    exit 1
}
echo "sysusers.d and tmpfiles.d files make the freeformd user (in dialout) and /var/lib/freeformd 0750"

# --offline: the unit file as written, no running manager needed.
report=$(systemd-analyze security --offline=true "$unit" 2>&1 || true)
line=$(printf '%s\n' "$report" | grep 'Overall exposure level' || true)
exposure=$(printf '%s\n' "$line" | sed -n 's/.*: \([0-9][0-9.]*\) .*/\1/p')
if [ -z "$exposure" ]; then
    printf '%s\n' "$report"
    echo "systemd-analyze security printed no exposure level" >&2
    exit 1
fi
echo "systemd-analyze security: exposure $exposure (limit 3.0)"
if awk -v e="$exposure" 'BEGIN { exit !(e > 3.0) }'; then
    printf '%s\n' "$report" | grep '✗'
    echo "the unit's exposure $exposure is above 3.0: harden it again" >&2
    exit 1
fi

# The daemon under the same system call filter and umask.
# Debian's python3-seccomp is for Debian's own interpreter.
py=/usr/bin/python3
[ -x "$py" ] || py=python3
if ! "$py" -c 'import seccomp' 2>/dev/null; then
    echo "skipped: the daemon under the unit's system call filter (python3-seccomp is not installed)"
    exit 0
fi
# The filter is live: sched_setscheduler (@resources, removed by the unit)
# fails under it, although any user may set SCHED_OTHER.
if ! chrt -o 0 true || "$py" systemd/seccomp-run.py "$unit_src" chrt -o 0 true 2>/dev/null; then
    echo "systemd/seccomp-run.py does not filter: sched_setscheduler passed" >&2
    exit 1
fi
umask_value=$(sed -n 's/^UMask=//p' "$unit_src")
mkdir -p "$dir/demo"
sed -e "s#\.\./demo-output#$dir/demo#" -e 's/^rate = .*/rate = 50000/' config/demo.toml > "$dir/demo/demo.toml"
if ! (umask "$umask_value" && "$py" systemd/seccomp-run.py "$unit_src" \
    "$bin" run --config "$dir/demo/demo.toml" --scans 1) > "$dir/run.log" 2>&1; then
    cat "$dir/run.log"
    echo "the daemon failed under the unit's system call filter" >&2
    exit 1
fi
result="$dir/demo/results/demo-cmm/1/result.json"
[ -f "$result" ] || { cat "$dir/run.log"; echo "no $result under the filter" >&2; exit 1; }
mode=$(stat -c %a "$result")
dmode=$(stat -c %a "$(dirname "$result")")
[ "$mode" = 640 ] && [ "$dmode" = 750 ] || {
    echo "under UMask=$umask_value result.json is $mode and its directory $dmode, not 640 and 750" >&2
    exit 1
}
echo "daemon ran the demo under the unit's system call filter; result.json $mode, its directory $dmode"
