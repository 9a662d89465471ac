"""The import graph of the project's packages: no cycles, layers pointing one way, no private names
borrowed across modules. Read from the source with ``ast`` (every import, those inside functions
too: a lazy import that hides a cycle is still a cycle), so it runs without Mitsuba or torch."""
from __future__ import annotations

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("harness", "methods", "scenes")

# Layers, lowest first: a module may import its own layer and the ones below, never one above.
# The contract (methods.base) is the bottom: both the engine and the methods import it, neither
# imports the other. Shared leaves (errors, atomic files, image metrics) sit just above it.
LAYERS = [
    ("contract", ("methods.base",)),
    ("leaves", ("harness.errors", "harness.files", "harness.metrics", "harness.flip", "harness.display", "scenes")),
    ("methods", ("methods",)),
    ("engine", ("harness.render",)),
    ("experiment", ("harness.experiment",)),
    ("report", ("harness.report",)),
    ("checks and bench", ("harness.checks", "harness.bench")),
    ("cli", ("harness.cli", "harness.__main__", "harness")),
]
# the engine and the methods are one floor: they may not import each other
SAME_FLOOR_APART = {("engine", "methods"), ("methods", "engine")}


def modules() -> dict[str, str]:
    found = {}
    for pkg in PACKAGES:
        for folder, _, files in os.walk(os.path.join(ROOT, pkg)):
            for name in files:
                if name.endswith(".py"):
                    rel = os.path.relpath(os.path.join(folder, name), ROOT)[:-3].replace(os.sep, ".")
                    found[rel[:-len(".__init__")] if rel.endswith(".__init__") else rel] = os.path.join(folder, name)
    return found


def imports(path: str, module: str, known: set) -> list[tuple[str, list[str], int]]:
    """(imported project module, names taken from it, line) for every import in the file."""
    tree = ast.parse(open(path).read(), path)
    out = []
    package = module if path.endswith("__init__.py") else module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.split(".")[0] in PACKAGES]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] not in PACKAGES:
                continue
            names = []
            for a in node.names:
                if f"{base}.{a.name}" in known:     # a submodule
                    out.append((f"{base}.{a.name}", [], node.lineno))
                else:
                    names.append(a.name)
            if names:
                out.append((base, names, node.lineno))
    return out


def layer(module: str) -> int:
    best, depth = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > depth:
                best, depth = i, len(p)
    assert best is not None, module
    return best


def graph():
    mods = modules()
    known = set(mods)
    edges = {m: {} for m in mods}
    for m, path in mods.items():
        for target, names, line in imports(path, m, known):
            if target in known and target != m:
                taken, first = edges[m].get(target, ([], line))
                edges[m][target] = (taken + names, first)
    return mods, edges


def test_no_module_imports_itself_through_others():
    _, edges = graph()
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):   # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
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
                cycles.append(sorted(comp))

    for v in edges:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_layers_point_one_way():
    _, edges = graph()
    wrong = []
    for m, targets in edges.items():
        for t, (_, line) in targets.items():
            a, b = layer(m), layer(t)
            if b > a or (LAYERS[a][0], LAYERS[b][0]) in SAME_FLOOR_APART:
                wrong.append(f"{m}:{line} imports {t} ({LAYERS[a][0]} -> {LAYERS[b][0]})")
    assert not wrong, "\n".join(wrong)


def private_attributes(path: str, module: str, known: set) -> list[str]:
    """``alias._name`` uses where ``alias`` is a project module this file imported."""
    tree = ast.parse(open(path).read(), path)
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                if f"{node.module}.{a.name}" in known:
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in known:
                    aliases[a.asname] = a.name
    return [f"{module}:{node.lineno} reads {aliases[node.value.id]}.{node.attr}" for node in ast.walk(tree)
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
            and node.attr.startswith("_") and not node.attr.startswith("__") and aliases[node.value.id] != module]


def test_no_private_name_is_borrowed_from_another_module():
    mods, edges = graph()
    borrowed = [f"{m}:{line} takes {n} from {t}" for m, targets in edges.items()
                for t, (names, line) in targets.items() for n in names if n.startswith("_") and n != "__version__"]
    known = set(mods)
    borrowed += [use for m, path in mods.items() for use in private_attributes(path, m, known)]
    assert not borrowed, "\n".join(borrowed)


def test_the_checker_sees_a_cycle_and_a_wrong_way_import(tmp_path):
    """The checks above can fail: a fake tree with a cycle and an engine module importing the report."""
    for rel, text in {"harness/__init__.py": "", "harness/render/__init__.py": "", "harness/report/__init__.py": "",
                      "harness/render/a.py": "def f():\n    from harness.report import b\n",
                      "harness/report/b.py": "from harness.render import a\nfrom harness.render.a import _x\n",
                      "harness/report/c.py": "from harness.render import a\nprint(a._y)\n",
                      "methods/__init__.py": "", "scenes/__init__.py": ""}.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    global ROOT
    old, ROOT = ROOT, str(tmp_path)
    try:
        _, edges = graph()
        assert "harness.report.b" in edges["harness.render.a"] and "harness.render.a" in edges["harness.report.b"]
        mods = modules()
        assert private_attributes(mods["harness.report.c"], "harness.report.c", set(mods)) == \
            ["harness.report.c:2 reads harness.render.a._y"]
        for check in (test_no_module_imports_itself_through_others, test_layers_point_one_way,
                      test_no_private_name_is_borrowed_from_another_module):
            try:
                check()
            except AssertionError:
                continue
            raise AssertionError(f"{check.__name__} passed on a broken tree")
    finally:
        ROOT = old
