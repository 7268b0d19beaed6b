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
