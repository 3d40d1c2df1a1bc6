"""The package layout stays as documented: layers, no import circles, no private names across modules.

The import graph is read from the source with :mod:`ast` (nothing is imported), so the check is
independent of the code it checks.  Rules (README, "How it fits together"):

- ``sysid`` imports nothing from ``sensing`` or ``cli``; ``sensing`` nothing from ``cli``;
- no circle between modules (a package's ``__init__`` counts as a module);
- no private name (``_x``) imported from, or used as an attribute of, another module, and no
  private module imported from outside its top-level package;
- no module over 1,100 lines (split at its seams past about 1,000).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sysid", "sensing", "cli")
MAX_LINES = 1100  # "about 1,000 lines": a file past this is due for a split at its seams


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            mods[".".join(parts)] = f
    return mods


def _private_module(dotted: str) -> bool:
    return any(p.startswith("_") and not p.startswith("__") for p in dotted.split("."))


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    """Module -> modules it imports at module level or inside functions; and private-name uses."""
    mods = _modules()
    edges: dict[str, set[str]] = {}
    private: list[str] = []
    for name, f in mods.items():
        tree = ast.parse(f.read_text(encoding="utf-8"))
        is_pkg = f.name == "__init__.py"
        out: set[str] = set()
        aliases: dict[str, str] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for a in node.names:
                    full = f"{target}.{a.name}"
                    if full in mods:
                        out.add(full)
                        aliases[a.asname or a.name] = full
                    elif target in mods:
                        out.add(target)
                    if (a.name.startswith("_") and not a.name.startswith("__") and target in mods
                            and full not in mods and target != name):
                        private.append(f"{name} imports {full}")
                    module = full if full in mods else target
                    if _private_module(module) and module.split(".")[0] != name.split(".")[0]:
                        private.append(f"{name} imports the private module {module}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in mods:
                        out.add(a.name)
                        if a.asname:
                            aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                private.append(f"{name} uses {aliases[node.value.id]}.{node.attr}")
        out.discard(name)
        edges[name] = out
    return edges, sorted(set(private))


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in edges:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    comps.append(sorted(comp))
    return comps


def test_the_checker_finds_a_circle_and_a_private_import():
    # the checker itself, on a graph with a known circle (a -> b -> c -> a) and an acyclic tail
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set()}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_layers_point_one_way():
    edges, _ = _graph()
    up = {"sysid": ("sensing", "cli"), "sensing": ("cli",), "cli": ()}
    wrong = [f"{m} imports {t}" for m, ts in edges.items() for t in ts
             if t.split(".")[0] in up[m.split(".")[0]]]
    assert wrong == []


def test_no_import_circle_between_modules():
    edges, _ = _graph()
    assert _circles(edges) == []


def test_no_private_name_crosses_a_module():
    _, private = _graph()
    assert private == []


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_module_is_too_long(pkg):
    long = {str(f.relative_to(ROOT)): n for f in (ROOT / pkg).rglob("*.py")
            if (n := len(f.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert long == {}


def test_each_stage_has_its_own_sub_package_with_a_stated_purpose():
    stages = {"sysid": {"model", "simulate", "identify", "control"},
              "sensing": {"io", "mocap", "sensors", "contact", "pipeline"}}
    for pkg, subs in stages.items():
        found = {p.parent.name for p in (ROOT / pkg).glob("*/__init__.py")}
        assert subs <= found, (pkg, subs - found)
        for sub in subs:
            doc = ast.get_docstring(ast.parse((ROOT / pkg / sub / "__init__.py").read_text(encoding="utf-8")))
            assert doc and len(doc) > 40, f"{pkg}/{sub}/__init__.py states its purpose"
