#!/usr/bin/python3
"""Runs a command under the unit's system call filter, without systemd.

The CI machine may not boot systemd, so `systemd-run -p SystemCallFilter=...`
is not available. This reads the unit's SystemCallFilter= lines, expands the
groups with systemd's own table (`systemd-analyze syscall-filter`), loads the
same allow list with libseccomp (python3-seccomp) and execs the command.
Like SystemCallErrorNumber=EPERM, a call outside the list fails with EPERM
(and is named on stderr by the kernel's audit log where there is one), so a
daemon that needs a forbidden call fails its run visibly.

usage: seccomp-run.py UNIT_FILE COMMAND [ARGS...]
"""

import errno
import os
import re
import subprocess
import sys

import seccomp


def group(name, seen):
    """The system calls of one @group, nested groups expanded."""
    if name in seen:
        return set()
    seen.add(name)
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter", name],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    calls = set()
    for line in out.splitlines()[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        calls |= group(item, seen) if item.startswith("@") else {item}
    return calls


def expand(items):
    calls = set()
    for item in items:
        calls |= group(item, set()) if item.startswith("@") else {item}
    return calls


def allowed(unit_text):
    """systemd's rule: the first non-~ line sets an allow list; each ~ line
    removes from it; a later plain line adds to it."""
    allow = set()
    for value in re.findall(r"^SystemCallFilter=(.*)$", unit_text, re.M):
        value = value.strip()
        if value.startswith("~"):
            allow -= expand(value[1:].split())
        else:
            allow |= expand(value.split())
    return allow


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    with open(sys.argv[1], encoding="utf-8") as f:
        allow = allowed(f.read())
    if not allow:
        sys.exit(f"{sys.argv[1]} has no SystemCallFilter= line")
    filt = seccomp.SyscallFilter(defaction=seccomp.ERRNO(errno.EPERM))
    known = 0
    for name in sorted(allow):
        try:
            filt.add_rule(seccomp.ALLOW, name)
            known += 1
        except (RuntimeError, ValueError, OSError):
            pass  # a call this architecture does not have
    print(f"seccomp-run: {known} system calls allowed", file=sys.stderr)
    # libseccomp sets no_new_privs itself (NoNewPrivileges=yes).
    filt.load()
    os.execvp(sys.argv[2], sys.argv[2:])


if __name__ == "__main__":
    main()
