#!/usr/bin/env python3
"""The crate's shape: functions over a line limit, module import circles and imports that
point up the layer order. Reads `src/` as text (no build).

    python3 scripts/code_shape.py [--limit 80]
"""
import os
import re
import sys

SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")
# Lower layers first: a module may import only from its own layer or those before it.
LAYERS = ["config", "rng", "io", "nn", "run", "env", "data", "dynamics", "policy", "eval",
          "bench", "pipeline", "cli"]
FN = re.compile(r"\s*(pub(\([^)]*\))?\s+)?(const\s+)?(unsafe\s+)?(async\s+)?fn\s+(\w+)")


def rust_files():
    for d, _, fs in os.walk(SRC):
        for f in sorted(fs):
            if f.endswith(".rs"):
                yield os.path.join(d, f)


def code_only(line):
    """The line without string and char literals or a trailing comment (for brace counts)."""
    line = re.sub(r'"(\\.|[^"\\])*"', '""', line)
    line = re.sub(r"'(\\.|[^'\\])'", "''", line)
    return line.split("//")[0]


def long_functions(limit):
    out = []
    for p in rust_files():
        lines = open(p).read().split("\n")
        for i, l in enumerate(lines):
            m = FN.match(l)
            if not m:
                continue
            depth, started, j = 0, False, i
            while j < len(lines):
                s = code_only(lines[j])
                for c in s:
                    if c == "{":
                        depth, started = depth + 1, True
                    elif c == "}":
                        depth -= 1
                if started and depth == 0:
                    break
                if not started and s.rstrip().endswith(";"):
                    break
                j += 1
            if started and j - i + 1 > limit:
                out.append((j - i + 1, os.path.relpath(p, SRC), i + 1, m.group(6)))
    return sorted(out, reverse=True)


def module_of(path):
    parts = os.path.relpath(path, SRC)[:-3].split("/")
    if parts[-1] == "mod":
        parts = parts[:-1]
    return "::".join(parts)


def import_graph():
    mods = {module_of(p): p for p in rust_files()
            if module_of(p) not in ("lib", "main") and "tests" not in module_of(p).split("::")}

    def resolve(path):
        parts = path.split("::")
        for k in range(len(parts), 0, -1):
            if "::".join(parts[:k]) in mods:
                return "::".join(parts[:k])
        return None

    edges = {m: set() for m in mods}
    for m, p in mods.items():
        src = open(p).read().split("#[cfg(test)]\nmod tests {")[0]
        for u in re.findall(r"crate::([\w:]+(?:::\{[^;]*\})?)", src):
            base = u.split("::{")[0]
            targets = [base]
            if "::{" in u:
                targets += [base + "::" + t for t in re.split(r"[,\s{}]+", u.split("::{", 1)[1])
                            if t and t != "self"]
            for t in targets:
                r = resolve(t)
                if r and r != m and not r.startswith(m + "::") and not m.startswith(r + "::"):
                    edges[m].add(r)
    return edges


def circles(edges):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found, n = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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
                found.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    return found


def upward(edges):
    top = lambda m: m.split("::")[0]
    return sorted((m, t) for m, ts in edges.items() for t in ts
                  if top(m) in LAYERS and top(t) in LAYERS
                  and LAYERS.index(top(t)) > LAYERS.index(top(m)))


def main():
    limit = int(sys.argv[sys.argv.index("--limit") + 1]) if "--limit" in sys.argv else 80
    fns = long_functions(limit)
    tests = [f for f in fns if "tests" in f[1]]
    print(f"functions over {limit} lines: {len(fns)} ({len(tests)} in tests)")
    for n, p, line, name in fns:
        print(f"  {n:4} {p}:{line} {name}")
    edges = import_graph()
    cs, up = circles(edges), upward(edges)
    print(f"modules: {len(edges)}; import circles: {len(cs)}; upward imports: {len(up)}")
    for c in cs:
        print("  circle:", " ".join(c))
    for m, t in up:
        print(f"  upward: {m} -> {t}")


if __name__ == "__main__":
    main()
