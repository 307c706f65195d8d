#!/usr/bin/env bash
# Checks a built freeformd package.
#   1. Its file list is exactly packaging/expected-files.txt plus the
#      derived paths (a man page per visible subcommand, every document).
#   2. With --install (as root): `dpkg -i`, then on the installed system
#      `freeformd --version`, `man -w freeformd`, the freeformd user in
#      dialout, /var/lib/freeformd 0750, the installed unit through
#      systemd/verify.sh (verify, security <= 3.0, the demo under its
#      system call filter), exit 2 final for a bad configuration, and a
#      result written by the daemon as the freeformd user under the unit's
#      umask readable by a member of the freeformd group and not by others.
#      The package is purged again at the end.
# usage: packaging/check-deb.sh DEB [--install]
set -euo pipefail
cd "$(dirname "$0")/.."
deb="$1"
install="${2:-}"
work=$(mktemp -d)
cleanup() {
    if [ -n "$install" ]; then
        userdel ffd-operator 2>/dev/null || true
        userdel ffd-other 2>/dev/null || true
        rm -rf /var/lib/freeformd/ci-check
        dpkg --purge freeformd >/dev/null 2>&1 || true
    fi
    rm -rf "$work"
}
trap cleanup EXIT
fail() { echo "check-deb: $*" >&2; exit 1; }

dpkg-deb -x "$deb" "$work/root"
bin="$work/root/usr/bin"
subcommands() { "$1" help | awk '/^Commands:/ { on = 1; next } /^$/ { on = 0 } on && $1 != "help" { print $1 }'; }
{
    grep -v '^#' packaging/expected-files.txt | sed '/^$/d'
    for s in $(subcommands "$bin/freeformd"); do echo "/usr/share/man/man1/freeformd-$s.1.gz"; done
    for f in docs/*.md docs/img/*.png; do echo "/usr/share/doc/freeformd/$f"; done
} | sort > "$work/expected"
dpkg-deb --contents "$deb" | awk '$1 !~ /^d/ { print $6 }' | sed 's#^\./#/#' | sort > "$work/actual"
if ! diff -u "$work/expected" "$work/actual" > "$work/diff"; then
    cat "$work/diff"
    fail "the package's file list differs from packaging/expected-files.txt (- missing, + unexpected)"
fi
dpkg-deb --info "$deb" conffiles | grep -qx '/etc/freeformd/example.toml' \
    || fail "/etc/freeformd/example.toml is not a conffile"
echo "package file list: $(wc -l < "$work/actual") files as expected"
# Stripped: no symbol table and no debug information in the shipped
# binary (.debug_gdb_scripts, which rustc always emits to name gdb's pretty
# printers, is not debug information and survives strip).
if readelf -S "$bin/freeformd" | grep -Eq '\.symtab|\.debug_(info|line|str|abbrev|ranges|loc|aranges)'; then
    fail "/usr/bin/freeformd is not stripped ([profile.release] strip)"
fi
echo "package: $(du -k "$deb" | cut -f1) KiB, /usr/bin/freeformd $(du -k "$bin/freeformd" | cut -f1) KiB, stripped"
[ -n "$install" ] || exit 0

[ "$(id -u)" = 0 ] || fail "--install needs root"
DEBIAN_FRONTEND=noninteractive dpkg -i "$deb" > "$work/dpkg.log" 2>&1 || { cat "$work/dpkg.log"; fail "dpkg -i failed"; }
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
[ "$(freeformd --version)" = "freeformd $version" ] || fail "freeformd --version says '$(freeformd --version)', not 'freeformd $version'"
page=$(man -w freeformd) || fail "man -w freeformd finds no page"
[ "$page" = /usr/share/man/man8/freeformd.8.gz ] || fail "man -w freeformd gives $page"
man -w freeformd-check-config > /dev/null || fail "no man page freeformd-check-config"
id -nG freeformd | tr ' ' '\n' | grep -qx dialout || fail "the freeformd user is not in dialout"
[ "$(stat -c '%a %U %G' /var/lib/freeformd)" = "750 freeformd freeformd" ] \
    || fail "/var/lib/freeformd is $(stat -c '%a %U %G' /var/lib/freeformd), not 750 freeformd freeformd"
echo "installed: $(freeformd --version), man page $page, user freeformd in dialout, /var/lib/freeformd 0750"

unit=/usr/lib/systemd/system/freeformd@.service
bash systemd/verify.sh /usr/bin/freeformd "$unit"

# A bad configuration is exit 2, and exit 2 is final under the unit.
printf '[instrument]\ntransport = "serial"\n' > "$work/bad.toml"
code=0
freeformd run --config "$work/bad.toml" 2> "$work/bad.err" || code=$?
[ "$code" = 2 ] || fail "a bad configuration exits $code, not 2"
grep -qx 'RestartPreventExitStatus=2' "$unit" || fail "the unit restarts after exit 2"
echo "bad configuration: exit 2, which the unit does not restart ($(head -c 120 "$work/bad.err"))"

# The daemon as the unit runs it: user freeformd, its groups, UMask.
umask_value=$(sed -n 's/^UMask=//p' "$unit")
demo=/var/lib/freeformd/ci-check
install -d -o freeformd -g freeformd -m 0750 "$demo"
sed -e "s#\.\./demo-output#$demo#" config/demo.toml > "$work/demo.toml"
chmod 644 "$work/demo.toml"
chmod 755 "$work"
(umask "$umask_value" && setpriv --reuid=freeformd --regid=freeformd --init-groups \
    freeformd run --config "$work/demo.toml" --scans 1) > "$work/run.log" 2>&1 \
    || { cat "$work/run.log"; fail "the daemon as user freeformd failed"; }
result="$demo/results/demo-cmm/1/result.json"
[ -f "$result" ] || { cat "$work/run.log"; fail "no $result"; }
useradd --system --no-create-home --groups freeformd ffd-operator
useradd --system --no-create-home ffd-other
runuser -u ffd-operator -- cat "$result" > /dev/null || fail "a member of group freeformd cannot read $result"
if runuser -u ffd-other -- cat "$result" > /dev/null 2>&1; then
    fail "a user outside group freeformd can read $result"
fi
echo "result $(stat -c '%a %U:%G' "$result") written as freeformd: readable by group freeformd, not by others"
