"""The tree's structure: module sizes, import cycles, private names, history.

Static checks on the source (ast), no JAX: every Python module of the
repository is at most 500 lines; jaxsf's modules import each other without
a cycle (imports inside functions included); no module uses another's
underscore names; no text about how the project was developed.
"""
import ast
import os
import re

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAX_LINES = 500
TOP = ("jaxsf", "sims", "tests")


def _modules():
    out = {}
    for top in TOP:
        for d, _, files in os.walk(os.path.join(REPO, top)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(d, f)
                    rel = os.path.relpath(path, REPO)[:-3].replace(os.sep, ".")
                    out[rel[:-len(".__init__")] if rel.endswith(".__init__") else rel] = path
    return out


MODULES = _modules()


def _tree(path):
    with open(path) as f:
        return ast.parse(f.read(), path)


def _imports(name, tree):
    """(imported module, names imported from it) for every import in ``tree``,
    relative to the repository's modules."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub, None) if sub in MODULES else (node.module, a.name))
    return [(m, n) for m, n in out if m in MODULES]


def test_modules_are_at_most_500_lines():
    long = {}
    for name, path in MODULES.items():
        with open(path) as f:
            n = sum(1 for _ in f)
        if n > MAX_LINES:
            long[name] = n
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_jaxsf_imports_have_no_cycle():
    graph = {m: {i for i, _ in _imports(m, _tree(p)) if i.startswith("jaxsf") and i != m}
             for m, p in MODULES.items() if m.startswith("jaxsf")}
    # A package's __init__ importing its own submodules is how it curates its API, not a cycle.
    for m in graph:
        graph[m] = {i for i in graph[m] if not (i.startswith(m + ".") and MODULES[m].endswith("__init__.py"))}
        graph[m] = {i for i in graph[m] if not m.startswith(i + ".") or not MODULES[i].endswith("__init__.py")}
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def _private(n):
    return n.startswith("_") and not (n.startswith("__") and n.endswith("__"))


def test_no_underscore_name_is_used_across_modules():
    bad = []
    for name, path in MODULES.items():
        tree = _tree(path)
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in MODULES:
                        aliases[a.asname or a.name] = sub
                    elif node.module in MODULES and _private(a.name):
                        bad.append(f"{name}: from {node.module} import {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in MODULES and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and _private(node.attr)):
                bad.append(f"{name}: {node.value.id}.{node.attr}")
    assert not bad, "underscore names used outside their module:\n" + "\n".join(sorted(set(bad)))


# Text about the development itself: numbered issues or rounds of work,
# attempts to get a machine, dated reruns.  docs/benchmarks.md dates its
# measurements by design.
HISTORY = re.compile(r"\b(issue|round|attempt)s? ?#?\d+|\bdevice attempts?\b|\bno machine\b|\b20\d\d-\d\d-\d\d\b",
                     re.IGNORECASE)


@pytest.mark.parametrize("top", ["jaxsf", "sims", "tests", "notebooks", "docs", "README.md"])
def test_no_development_history_in_the_tree(top):
    root = os.path.join(REPO, top)
    paths = [root] if os.path.isfile(root) else [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs]
    hits = []
    for p in paths:
        if not p.endswith((".py", ".md", ".ipynb", ".txt")) or p.endswith("benchmarks.md") or p == __file__:
            continue
        with open(p, errors="replace") as f:
            for i, line in enumerate(f, 1):
                if HISTORY.search(line):
                    hits.append(f"{os.path.relpath(p, REPO)}:{i}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_every_import_of_the_projects_modules_resolves():
    """Each ``from M import N`` of a jaxsf/sims/tests module, inside
    functions included (lazy imports run only on their path), names a
    module or an attribute that exists."""
    import importlib

    bad = []
    for name, path in MODULES.items():
        for node in ast.walk(_tree(path)):
            if not (isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                    and node.module.split(".")[0] in TOP):
                continue
            try:
                mod = importlib.import_module(node.module)
            except ImportError as exc:
                bad.append(f"{name}:{node.lineno}: {node.module}: {exc}")
                continue
            for a in node.names:
                if not hasattr(mod, a.name) and f"{node.module}.{a.name}" not in MODULES:
                    bad.append(f"{name}:{node.lineno}: from {node.module} import {a.name}")
    assert not bad, "\n".join(bad)
