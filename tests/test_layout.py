"""The package's layers import one way: model -> physics -> dynamics / statics -> control.

studies and the CLI compose the layers and hold no physics; a layer never imports a higher one
(nor its sibling: dynamics and statics are independent), and no layer imports the CLI, the
figures or the recordings.
"""

import ast
from pathlib import Path

import warp_softarm

LAYERS = {"model": 0, "physics": 1, "dynamics": 2, "statics": 2, "control": 3}
IO_MODULES = {"cli", "commands", "figures", "figures_static", "figures_control", "recording"}
ROOT = Path(warp_softarm.__file__).parent


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def test_layers_import_one_way():
    violations = []
    for layer, rank in LAYERS.items():
        for path in (ROOT / layer).rglob("*.py"):
            for module in _imports(path):
                parts = module.split(".")
                if parts[0] != "warp_softarm" or len(parts) < 2:
                    continue
                other = parts[1]
                if other in IO_MODULES or (other in LAYERS and other != layer and LAYERS[other] >= rank):
                    violations.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not violations, violations


def test_every_layer_is_a_package_with_its_kernels():
    for layer in LAYERS:
        assert (ROOT / layer / "__init__.py").is_file(), layer
    for layer in ("dynamics", "statics", "control"):
        assert any((ROOT / layer / "kernels").glob("*.py")), layer
    assert not (ROOT / "kernels").exists()  # no shared kernel drawer: kernels sit beside their problem


def test_no_import_cycles_between_modules():
    """No two modules of the package import each other, directly or through others, counting the
    imports inside functions (a cycle hidden in a function body is still a tangle: the explicit
    and implicit engines once imported each other that way)."""
    modules = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        modules[name] = path
    graph = {}
    for name, path in modules.items():
        targets = set()
        for module in _imports(path):
            while module and module not in modules:
                module = module.rpartition(".")[0]
            if module and module != name and not name.startswith(module + ".") and not module.endswith("__init__"):
                if modules[module].name != "__init__.py":
                    targets.add(module)
        graph[name] = targets
    cycles = []
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in graph[node]:
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles
