"""The package's shape: imports point down one DAG of layers, at module tops, and modules stay small."""

import ast
from pathlib import Path

import mjxnav

PACKAGE = Path(mjxnav.__file__).parent

LAYERS = (
    ("errors", "io_safe", "resources", "scenarios", "config"),
    ("sim",),
    ("task",),
    ("learn",),
    ("evaluation",),
    ("viz",),
    ("runs", "deploy"),
    ("cli",),
    ("train", "sweep", "distill", "evaluate", "render", "export", "sim2sim", "arena", "__main__"),
)
"""The floors, bottom first: a module imports only from its own floor or those below it."""

LAZY_ALLOWED = {"onnx", "onnxruntime", "imageio_ffmpeg"}
"""Optional extras, imported where they are used so the package runs without them."""

MAX_LINES = 600


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        name = ".".join(("mjxnav",) + parts).removesuffix(".__init__")
        yield name, path


def _runtime_imports(tree):
    """ImportFrom / Import nodes, skipping `if TYPE_CHECKING:` blocks (annotations only)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for n in ast.walk(node)}
    return [n for n in ast.walk(tree)
            if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) not in skip]


def _targets(node, modules):
    if isinstance(node, ast.ImportFrom):
        if not (node.module or "").startswith("mjxnav"):
            return set()
        out = set()
        for a in node.names:
            sub = f"{node.module}.{a.name}"
            out.add(sub if sub in modules else node.module)
        return out
    return {a.name for a in node.names if a.name.startswith("mjxnav")}


def _floor(module: str) -> int:
    top = module.split(".")[1] if module.count(".") else ""
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise AssertionError(f"{module} is on no floor of LAYERS")


def _graph():
    modules = dict(_modules())
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        deps = set()
        for node in _runtime_imports(tree):
            deps |= _targets(node, modules)
        graph[name] = {d for d in deps if d in modules and d != name and d != "mjxnav"}
    return graph


def test_import_graph_is_a_dag_of_floors():
    graph = _graph()
    for module, deps in graph.items():
        if module == "mjxnav":
            continue
        for dep in deps:
            assert _floor(dep) <= _floor(module), f"{module} imports {dep}, a floor above it"
    state = {}

    def visit(u, path):
        state[u] = 1
        for v in sorted(graph[u]):
            assert state.get(v) != 1, "import cycle: " + " -> ".join(path[path.index(v):] + [v])
            if v not in state:
                visit(v, path + [v])
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert graph["mjxnav.scenarios"] == set()
    assert not any(d.startswith("mjxnav.sim") for d in graph["mjxnav.config.validation"])


def test_imports_sit_at_module_tops():
    """Inside functions only the optional extras (and the package's lazy `NavEnv`)."""
    for name, path in _modules():
        if name == "mjxnav":
            continue
        tree = ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        for node in _runtime_imports(tree):
            if id(node) in top:
                continue
            root = (node.module if isinstance(node, ast.ImportFrom) else node.names[0].name)
            assert root.split(".")[0] in LAZY_ALLOWED, f"{path}:{node.lineno}: {ast.unparse(node)}"


def test_modules_stay_small():
    for name, path in _modules():
        lines = len(path.read_text().splitlines())
        assert lines <= MAX_LINES, f"{name} has {lines} lines (at most {MAX_LINES})"
