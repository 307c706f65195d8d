#!/usr/bin/env python3
"""Narrow `pub` to `pub(crate)` for library items that no binary, test, bench
or simulator names (issue 26: `pub` only what they use).

Usage: tools/narrow_pub.py ROOT [--keep NAME ...]

Conservative by construction: an item stays public when its name appears as
a word anywhere in src/main.rs, tests/, benches/ or simulators/ (a common
field name such as `x` keeps every field of that name public), and every
field of a struct the outside builds with `..base` stays public. The compiler
then names what must stay public after all (a re-export of a narrowed item,
E0364/E0365; a narrowed type in a public signature, `private_interfaces`):
pass those names with --keep and run it again on the committed tree. The
kept names of the pass that landed are in tools/narrow_pub.keep."""
import re, sys, os, json
root = sys.argv[1]
keep = set(sys.argv[sys.argv.index('--keep')+1:]) if '--keep' in sys.argv else set()
def files(d, skip=()):
    for dp, dn, fn in os.walk(d):
        dn[:] = [x for x in dn if x not in ('target',) + skip]
        for f in fn:
            if f.endswith('.rs'): yield os.path.join(dp, f)
ext = ''
for d in ('tests', 'benches', 'simulators', 'examples'):
    for f in files(os.path.join(root, d)): ext += open(f).read()
ext += open(os.path.join(root, 'src/main.rs')).read()
words = set(re.findall(r'[A-Za-z_][A-Za-z0-9_]*', ext)) | keep
# Structs the outside builds with `..base`: every field must stay public.
updated = set()
for m in re.finditer(r'\b([A-Z][A-Za-z0-9_]*) \{', ext):
    depth = 0; k = m.end() - 1
    while k < len(ext):
        c = ext[k]
        if c == '{': depth += 1
        elif c == '}':
            depth -= 1
            if depth == 0: break
        elif depth == 1 and ext.startswith('..', k) and ext[k+2:k+3] not in ('}', ' ', '\n', '='):
            updated.add(m.group(1)); break
        k += 1
struct_start = re.compile(r'^\s*pub(?:\([a-z]+\))? struct ([A-Za-z_][A-Za-z0-9_]*)')
item = re.compile(r'^(\s*)pub ((?:async |unsafe |const )*(?:fn|struct|enum|const|type|trait|static|mod) )([A-Za-z_][A-Za-z0-9_]*)')
field = re.compile(r'^(\s+)pub ([a-z_][a-z0-9_]*): ')
puse = re.compile(r'^(\s*)pub use ')
changed = []
for f in files(os.path.join(root, 'src')):
    rel = os.path.relpath(f, root)
    if rel == 'src/main.rs' or rel == 'src/lib.rs' or rel.endswith('closed_set.rs'): continue
    lines = open(f).read().split('\n')
    out = []; in_test = False; i = 0; current = None
    while i < len(lines):
        l = lines[i]
        if l.startswith('#[cfg(test)]'): in_test = True
        sm = struct_start.match(l)
        if sm: current = sm.group(1)
        elif re.match(r'^\S', l) and not l.startswith(('#', '/')): current = None
        if not in_test:
            m = item.match(l)
            if m and not m.group(2).startswith('mod') and m.group(3) not in words:
                l = m.group(1) + 'pub(crate) ' + l[len(m.group(1)) + 4:]
                changed.append((rel, i + 1, m.group(3)))
            else:
                m = field.match(l)
                if m and m.group(2) not in words and current not in updated:
                    l = m.group(1) + 'pub(crate) ' + l[len(m.group(1)) + 4:]
                    changed.append((rel, i + 1, m.group(2)))
                elif puse.match(l):
                    # the whole statement, possibly over several lines
                    j = i; stmt = l
                    while not stmt.rstrip().endswith(';'):
                        j += 1; stmt += '\n' + lines[j]
                    names = re.findall(r'([A-Za-z_][A-Za-z0-9_]*)\s*(?=[,}]|;|$)', re.sub(r'.*::\{', '', stmt.replace('\n', ' ')))
                    names = [n for n in re.findall(r'[A-Za-z_][A-Za-z0-9_]*', stmt.split('use', 1)[1]) if n not in ('self', 'super', 'crate', 'as')]
                    if not any(n in words for n in names):
                        stmt = puse.sub(lambda m: m.group(1) + 'pub(crate) use ', stmt, count=1)
                        changed.append((rel, i + 1, 'use'))
                    out.extend(stmt.split('\n')); i = j + 1; continue
        out.append(l); i += 1
    open(f, 'w').write('\n'.join(out))
json.dump(changed, open('/tmp/narrowed.json', 'w'))
print(len(changed), 'narrowed;', 'kept whole:', sorted(updated))
