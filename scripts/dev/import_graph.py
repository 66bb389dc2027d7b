#!/usr/bin/env python3
"""Import cycles between the files of crates/depthkit/src, and between its top-level modules.

Reads every `.rs` file, resolves each `use crate::…` / `use super::…` / `use self::…` (and
uniform paths such as `use child::X`) and every inline `crate::…` / `super::…` path to the file
that *defines* the named item, following re-exports (`pub use`) to their source. A file that
only re-exports a name (`lib.rs`, a facade `mod.rs`) does not depend on it. `#[cfg(test)]`
modules are left out (tests may reach anywhere). Comments and string literals are ignored.

Two reports:
- file cycles: files that import each other, directly or through other files;
- layer cycles: top-level modules (`train`, `eval`, `predictor`, ...) that do. Without any,
  the modules form layers, printed lowest first: each imports only from the ones before it.

Exit status 1 if there is a cycle of either kind, else 0. Plain Python 3, no dependencies.

    python3 scripts/dev/import_graph.py [--root crates/depthkit/src] [--edges] [--with-tests]
"""

import argparse
import os
import re
import sys

ITEM_RE = re.compile(
    r"\b(?:struct|enum|fn|trait|type|const|static|union|mod|macro_rules!)\s+(r#)?([A-Za-z_]\w*)"
)
IDENT_RE = re.compile(r"[A-Za-z_]\w*")


def strip(text):
    """`text` with comments, string and char literals blanked (newlines kept)."""
    out = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append("\n" * text.count("\n", i, j))
            i = j
        elif c == "r" and re.match(r'r#*"', text[i:i + 260]) and not re.match(r"\w", text[i - 1:i] or " "):
            m = re.match(r'r(#*)"', text[i:])
            close = '"' + m.group(1)
            j = text.find(close, i + len(m.group(0)))
            j = n if j < 0 else j + len(close)
            out.append('""' + "\n" * text.count("\n", i, j))
            i = j
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            out.append('""' + "\n" * text.count("\n", i, j))
            i = j + 1
        elif c == "'":
            m = re.match(r"'(\\.[^']*|[^\\'])'", text[i:i + 12])
            if m:
                out.append("' '")
                i += len(m.group(0))
            else:  # a lifetime
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def parse_tree(s):
    """A use tree (`a::b::{c, d as e, f::*}`) → [(segments, alias)]; alias None for `*`."""
    s = "".join(s.split())
    pos = 0

    def tree(prefix):
        nonlocal pos
        segs = list(prefix)
        res = []
        while True:
            if s.startswith("{", pos):
                pos += 1
                while not s.startswith("}", pos):
                    res += tree(segs)
                    if s.startswith(",", pos):
                        pos += 1
                pos += 1
                return res
            if s.startswith("*", pos):
                pos += 1
                return [(segs + ["*"], None)]
            m = IDENT_RE.match(s, pos)
            if not m:
                return res
            pos = m.end()
            name = m.group(0)
            if s.startswith("::", pos):
                pos += 2
                segs.append(name)
                continue
            alias = name
            if s.startswith("as", pos) and IDENT_RE.match(s, pos + 2):
                m2 = IDENT_RE.match(s, pos + 2)
                alias, pos = m2.group(0), m2.end()
            if name == "self":
                alias = segs[-1] if alias == "self" and segs else alias
                return [(segs, alias)]
            return [(segs + [name], alias)]

    return tree([])


class Module:
    def __init__(self, path, file, test=False):
        self.path = path  # tuple of segments, () for the crate root
        self.file = file
        self.test = test
        self.items = set()
        self.uses = []  # (segments, alias, public, span)
        self.inline = []  # inline paths (segments)
        self.code = ""  # code outside use statements


def file_module(root, rel):
    parts = rel[:-3].split(os.sep)
    if parts[-1] in ("lib", "main") and len(parts) == 1:
        return ()
    if parts[-1] == "mod":
        parts = parts[:-1]
    return tuple(parts)


def scan(root, with_tests):
    modules = {}
    for dirpath, _, files in os.walk(root):
        for f in sorted(files):
            if not f.endswith(".rs"):
                continue
            full = os.path.join(dirpath, f)
            rel = os.path.relpath(full, root)
            with open(full, encoding="utf-8") as fh:
                text = strip(fh.read())
            parse_file(modules, file_module(root, rel), rel, text, with_tests)
    return modules


USE_RE = re.compile(r"(?:\bpub(?:\s*\([^)]*\))?\s+)?\buse\s+([^;]*);")
MOD_RE = re.compile(r"((?:#\s*\[[^\]]*\]\s*)*)(?:pub(?:\s*\([^)]*\))?\s+)?mod\s+([A-Za-z_]\w*)\s*\{")
PATH_RE = re.compile(r"\b(crate|super|self)((?:\s*::\s*[A-Za-z_]\w*)+)")


def parse_file(modules, path, rel, text, with_tests):
    """Splits `text` into its module and inline modules, collecting items, uses and paths."""
    spans = []  # (start, end, module path, test)

    def walk(start, end, mpath, test):
        pos, inner = start, []
        while True:
            m = MOD_RE.search(text, pos, end)
            if not m:
                break
            attrs = m.group(1)
            is_test = test or bool(re.search(r"cfg\s*\(\s*test\s*\)", attrs))
            depth, j = 1, m.end()
            while j < end and depth:
                depth += {"{": 1, "}": -1}.get(text[j], 0)
                j += 1
            inner.append((m.start(), j))
            walk(m.end(), j - 1, mpath + (m.group(2),), is_test)
            pos = j
        spans.append((start, end, mpath, test, inner))

    walk(0, len(text), path, False)
    for start, end, mpath, test, inner in spans:
        parts, pos = [], start
        for a, b in inner:
            parts.append(text[pos:a])
            pos = b
        parts.append(text[pos:end])
        body = " ".join(parts)
        mod = modules.setdefault(mpath, Module(mpath, rel, test))
        mod.file, mod.test = rel, test
        if test and not with_tests:
            continue
        code = body
        for m in USE_RE.finditer(body):
            public = m.group(0).lstrip().startswith("pub")
            for segs, alias in parse_tree(m.group(1)):
                mod.uses.append((segs, alias, public))
            code = code.replace(m.group(0), " ")
        mod.code = code
        for m in ITEM_RE.finditer(body):
            mod.items.add(m.group(2))
        for m in PATH_RE.finditer(code):
            segs = [m.group(1)] + [s.strip() for s in m.group(2).split("::") if s.strip()]
            mod.inline.append(segs)


def absolute(modules, mpath, segs):
    """`segs` as seen from module `mpath`, made absolute; None for an external crate."""
    segs = list(segs)
    if not segs:
        return None
    if segs[0] == "crate":
        return segs[1:]
    base = list(mpath)
    if segs[0] in ("self", "super"):
        while segs and segs[0] in ("self", "super"):
            if segs.pop(0) == "super":
                base = base[:-1]
        return base + segs
    if tuple(base + [segs[0]]) in modules:  # a uniform path to a child module
        return base + segs
    return None


def resolve(modules, segs, seen=None):
    """The module (path) defining `segs` (absolute), following re-exports."""
    seen = seen or set()
    key = tuple(segs)
    if key in seen:
        return None
    seen.add(key)
    i = 0
    while i < len(segs) and tuple(segs[: i + 1]) in modules:
        i += 1
    mpath, rest = tuple(segs[:i]), segs[i:]
    mod = modules.get(mpath)
    if mod is None:
        return None
    if not rest or rest[0] == "*" or rest[0] in mod.items:
        return mpath
    name = rest[0]
    for useg, alias, _ in mod.uses:
        if alias == name or (alias is None and useg[-1] == "*"):
            target = absolute(modules, mpath, useg if alias else useg[:-1] + [name])
            if target is None:
                continue
            got = resolve(modules, target + rest[1:], seen)
            if got is not None:
                return got
    return mpath


def edges(modules, with_tests):
    out = {}
    for mpath, mod in modules.items():
        if mod.test and not with_tests:
            continue
        src = mod.file
        targets = []
        for segs, alias, public in mod.uses:
            # A re-export nobody in this module uses is the module's interface, not a need.
            if public and alias and not re.search(r"\b%s\b" % re.escape(alias), mod.code):
                continue
            if public and alias is None:
                continue
            a = absolute(modules, mpath, segs)
            if a is not None:
                targets.append(a)
        for segs in mod.inline:
            a = absolute(modules, mpath, segs)
            if a is not None:
                targets.append(a)
        for a in targets:
            t = resolve(modules, a)
            if t is None or modules[t].file == src:
                continue
            out.setdefault(src, set()).add(modules[t].file)
    return out


def sccs(graph):
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, result, counter = {}, {}, [], set(), [], [0]
    nodes = set(graph) | {t for ts in graph.values() for t in ts}

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                result.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return result


def top(file):
    first = file.split(os.sep)[0]
    return None if first in ("lib.rs", "main.rs") else first[:-3] if first.endswith(".rs") else first


def layers(graph):
    """Top-level modules in layers: each imports only from earlier layers."""
    nodes = set(graph) | {t for ts in graph.values() for t in ts}
    done, result = set(), []
    while len(done) < len(nodes):
        layer = sorted(n for n in nodes - done if graph.get(n, set()) <= done)
        if not layer:
            break
        result.append(layer)
        done |= set(layer)
    return result


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_root = os.path.normpath(os.path.join(here, "..", "..", "crates", "depthkit", "src"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default=default_root, help="the crate's src folder")
    ap.add_argument("--edges", action="store_true", help="print every file-level import edge")
    ap.add_argument("--with-tests", action="store_true", help="count #[cfg(test)] modules too")
    args = ap.parse_args()

    modules = scan(args.root, args.with_tests)
    graph = edges(modules, args.with_tests)
    if args.edges:
        for src in sorted(graph):
            for dst in sorted(graph[src]):
                print(f"{src} -> {dst}")

    tops = {}
    for src, dsts in graph.items():
        for dst in dsts:
            a, b = top(src), top(dst)
            if a and b and a != b:
                tops.setdefault(a, set()).add(b)
                # Why: name one file edge per module edge, for the report.
                tops.setdefault((a, b), set()).add(f"{src} -> {dst}")
    mod_graph = {k: v for k, v in tops.items() if isinstance(k, str)}

    bad = 0
    for comp in sccs(graph):
        bad += 1
        print("file cycle: " + " , ".join(comp))
        members = set(comp)
        for src in comp:
            for dst in sorted(graph.get(src, ()) & members):
                print(f"    {src} -> {dst}")
    for comp in sccs(mod_graph):
        bad += 1
        print("layer cycle: " + " , ".join(comp))
        members = set(comp)
        for a in comp:
            for b in sorted(mod_graph.get(a, ()) & members):
                for e in sorted(tops[(a, b)]):
                    print(f"    {e}")
    if bad:
        print(f"{bad} cycle(s)")
        return 1
    n = len({f for f in graph} | {t for ts in graph.values() for t in ts})
    print(f"no import cycles among {n} files; layers, lowest first:")
    for i, layer in enumerate(layers(mod_graph)):
        print(f"  {i}: {' '.join(layer)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
