"""The package's import graph: no module imports one that imports it back (at module level or inside a function),
and the method's defaults (hoi.amodal) import the learned backends (hoi.models) only inside the functions that build
one."""
import ast
from pathlib import Path

import hoi

ROOT = Path(hoi.__file__).parent


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(module imported, whether at module level) for each hoi import in path, relative ones resolved."""
    name = _module(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from . import x` names a submodule where one exists
            targets = [f"{target}.{a.name}" for a in node.names if (ROOT.parent / f"{target}.{a.name}".replace(".", "/")).with_suffix(".py").is_file()] or [target]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        found += [(t, id(node) in top) for t in targets if t == "hoi" or t.startswith("hoi.")]
    return found


def _graph() -> dict[str, list[tuple[str, bool]]]:
    return {_module(p): _imports(p) for p in ROOT.rglob("*.py")}


def test_no_import_cycles():
    graph = {m: {t for t, _ in edges if t != m} for m, edges in _graph().items()}
    cycles = []

    def visit(m, path, on_path, done):
        on_path.add(m)
        path.append(m)
        for t in sorted(graph.get(m, ())):
            if t in on_path:
                cycles.append(path[path.index(t):] + [t])
            elif t not in done:
                visit(t, path, on_path, done)
        path.pop()
        on_path.discard(m)
        done.add(m)

    done: set[str] = set()
    for m in sorted(graph):
        if m not in done:
            visit(m, [], set(), done)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_method_does_not_import_learned_backends_at_module_level():
    offenders = [(m, t) for m, edges in _graph().items() if m.startswith("hoi.amodal")
                 for t, top in edges if top and t.startswith("hoi.models")]
    assert not offenders


def test_the_graph_is_read():  # the walk itself must see the imports it checks
    graph = _graph()
    assert ("hoi.amodal.btf_warping", True) in graph["hoi.amodal.fusion_attention"]
    assert ("hoi.models.backends", False) in graph["hoi.amodal.pipeline"]


def test_the_command_line_is_built_without_the_services_libraries():
    """Every `hoi` command builds the whole parser, the service commands' included; importing FastAPI and Redis
    for it cost 0.8 s at each one (`hoi --help` took 1.3 s). A fresh interpreter, so that no other test's imports
    count."""
    import subprocess
    import sys

    code = ("import sys, hoi.cli; hoi.cli.build_parser(); "
            "print(' '.join(m for m in ('fastapi', 'redis', 'celery', 'boto3', 'torch') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == ""
