"""The shape of the house: imports go one way and no module reaches into another's privates."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mocaplab", "data_synth")


def modules():
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def imports(name: str, path: Path):
    """(module imported, names taken from it) for every import in the file, lazy ones included."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[: len(base) - node.level + 1]
                target = ".".join(stem + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, [a.name for a in node.names]


def graph():
    mods = modules()
    edges = {m: set() for m in mods}
    private = []
    for m, path in mods.items():
        for target, names in imports(m, path):
            submodules = [n for n in names if f"{target}.{n}" in mods]  # `from . import bar`
            edges[m].update(f"{target}.{n}" for n in submodules)
            for n in names:
                if n.startswith("_") and not n.startswith("__") and target in mods and target != m:
                    private.append(f"{m} imports {n} from {target}")
            if target in mods and target != m and (not names or len(submodules) < len(names)):
                edges[m].add(target)
    return edges, private


def test_no_module_imports_another_modules_private_names():
    _, private = graph()
    assert private == []


def test_no_two_modules_import_each_other():
    edges, _ = graph()
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):  # Tarjan's strongly connected components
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
    assert cycles == []


@pytest.mark.parametrize("name", sorted(modules()))
def test_every_module_says_what_it_is(name):
    doc = ast.get_docstring(ast.parse(modules()[name].read_text()))
    assert doc and len(doc.splitlines()[0]) > 10
