"""The layout rules of docs/design.md, checked on the shipped source (no bpy needed).

- core/ is pure numpy: it imports no Blender module;
- the layers import downwards only: core -> blender -> bake -> the rest;
- no import cycle between modules (module-level imports);
- no ``_private`` name of one module used by another;
- no module over 600 lines, no class over 250.
"""
import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = ("core", "blender", "bake", "command_line", "evaluation", "farm", "operators", "panels")
LAYER = {"core": 0, "blender": 1, "bake": 2}
BLENDER_MODULES = {"bpy", "mathutils", "bmesh", "gpu", "bl_math", "idprop"}
MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 250


def shipped_files():
    out = {}
    for name in sorted(os.listdir(ROOT)):
        path = os.path.join(ROOT, name)
        if name.endswith(".py"):
            out[name[:-3]] = path
        elif name in SHIPPED:
            for dirpath, _, files in os.walk(path):
                for f in sorted(files):
                    if f.endswith(".py"):
                        rel = os.path.relpath(os.path.join(dirpath, f), ROOT)[:-3].replace(os.sep, ".")
                        out[rel[:-len(".__init__")] if rel.endswith(".__init__") else rel] = \
                            os.path.join(dirpath, f)
    return out


FILES = shipped_files()
TREES = {m: ast.parse(open(p, encoding="utf-8").read(), p) for m, p in FILES.items()}


def resolve(module, level, name):
    """The dotted module a relative import of ``module`` names."""
    is_package = FILES[module].endswith("__init__.py")
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def relative_imports(module, top_level_only):
    """[(imported module, the names taken from it)] of the module's relative imports."""
    tree = TREES[module]
    nodes = tree.body if top_level_only else ast.walk(tree)
    out = []
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level:
            target = resolve(module, node.level, node.module)
            for alias in node.names:
                sub = f"{target}.{alias.name}" if target else alias.name
                if sub in FILES:
                    out.append((sub, alias.asname or alias.name, None))
                else:
                    out.append((target, alias.asname or alias.name, alias.name))
    return out


def test_the_rules_see_the_whole_package():
    assert {"core.sh", "blender.geometry", "bake.job", "operators.bake", "live"} <= set(FILES)
    assert len(FILES) > 80


def test_core_imports_no_blender_module():
    bad = []
    for module, tree in TREES.items():
        if not module.startswith("core."):
            continue
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                     else [])
            bad += [(module, n) for n in names if n.split(".")[0] in BLENDER_MODULES]
    assert bad == []


def test_layers_import_downwards_only():
    bad = []
    for module in FILES:
        layer = LAYER.get(module.split(".")[0])
        if layer is None:
            continue
        for target, _, _ in relative_imports(module, top_level_only=False):
            top = target.split(".")[0]
            if LAYER.get(top, 99) > layer:
                bad.append((module, target))
    assert bad == []


def test_no_import_cycle():
    graph = {m: {t for t, _, _ in relative_imports(m, top_level_only=True) if t in FILES and t != m}
             for m in FILES}
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert cycles == []


def test_no_private_name_crosses_modules():
    bad = []
    for module, tree in TREES.items():
        aliases = {}
        for target, local, name in relative_imports(module, top_level_only=False):
            if name is not None and name.startswith("_") and not name.startswith("__"):
                bad.append((module, f"{target}.{name}"))
            if name is None:
                aliases[local] = target
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                bad.append((module, f"{aliases[node.value.id]}.{node.attr}"))
    assert bad == []


@pytest.mark.parametrize("module", sorted(FILES))
def test_size_limits(module):
    lines = open(FILES[module], encoding="utf-8").read().count("\n")
    assert lines <= MAX_MODULE_LINES, f"{module}: {lines} lines"
    big = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(TREES[module])
           if isinstance(n, ast.ClassDef) and n.end_lineno - n.lineno + 1 > MAX_CLASS_LINES]
    assert big == []
