"""The house's shape: hpe_jax's role folders import one way (each only from the folders below it), no
module of the repository is part of an import circle, and hpe_jax's top level holds the command modules
and the parsers only. Read from the source (every import statement, in functions too), not at run time."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("hpe_jax", "experiments", "data_builders", "benchmarks")
# hpe_jax's folders, lowest first: a module may import its own folder and the folders before it.
FOLDER_ORDER = ("core", "data", "synthetic", "occlusion", "builds", "nn", "evaluation", "training", "harness", "tools")
TOP = "<top>"  # hpe_jax/*.py: the parsers (cli) and one command module per `python -m hpe_jax.<tool>`
COMMANDS = {"train", "lsr", "evaluate", "teacher", "pretrained", "export_onnx", "peers", "predict"}


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            if "dummy_data" not in p.parts:
                out[module_name(p)] = p
    return out


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The repository modules ``path`` imports (``from a.b import c`` is ``a.b.c`` where that is a module)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] in PACKAGES}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                out.add(full if full in known else node.module)
    return {m for m in out if m in known}


def folder(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in FOLDER_ORDER) else TOP


def test_hpe_jax_folders_import_one_way():
    known = modules()
    rank = {f: i for i, f in enumerate((*FOLDER_ORDER, TOP))}
    wrong = []
    for mod, path in known.items():
        if not mod.startswith("hpe_jax."):
            continue
        for dep in imports(path, known):
            assert dep.split(".")[0] == "hpe_jax", f"{mod} imports {dep}: hpe_jax never imports {dep.split('.')[0]}"
            if rank[folder(dep)] > rank[folder(mod)]:
                wrong.append(f"{mod} ({folder(mod)}) imports {dep} ({folder(dep)})")
    assert not wrong, "imports against the folder order " + " < ".join(FOLDER_ORDER) + ":\n" + "\n".join(wrong)


def test_no_import_circle_in_the_repository():
    known = modules()
    graph = {m: imports(p, known) - {m} for m, p in known.items()}
    state, circles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                circles.append(" -> ".join([*stack[stack.index(d) :], d]))
            elif d not in state:
                visit(d, [*stack, d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_the_top_level_holds_the_commands_and_the_parsers_only():
    top = {p.stem for p in (REPO / "hpe_jax").glob("*.py")} - {"__init__"}
    assert top == COMMANDS | {"cli"}, top
    folders = {p.name for p in (REPO / "hpe_jax").iterdir() if (p / "__init__.py").is_file()}
    assert folders == set(FOLDER_ORDER), folders
    for name in FOLDER_ORDER:  # each folder says in one docstring what it holds and may import
        doc = ast.get_docstring(ast.parse((REPO / "hpe_jax" / name / "__init__.py").read_text()))
        assert doc and "import" in doc.lower(), name
    for name in COMMANDS:  # a command module parses, then loads its tool (hpe_jax.cli.run)
        tree = ast.parse((REPO / "hpe_jax" / f"{name}.py").read_text())
        deps = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        assert deps <= {"cli"}, (name, deps)


def test_only_builds_loads_the_dataset_builders():
    """The builders (data_builders/) import occlusion and synthetic: the folder that loads them, even by
    name through importlib, sits above those two (the order above), and no other hpe_jax module names them."""
    names = [
        str(p.relative_to(REPO))
        for p in (REPO / "hpe_jax").rglob("*.py")
        if "data_builders"
        in "".join(
            ast.unparse(n)
            for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, (ast.Import, ast.ImportFrom, ast.Call))
        )
    ]
    assert names == ["hpe_jax/builds/datasets.py"], names
