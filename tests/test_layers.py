"""The import graph of the project: one-way layers, no cycles, no private names across modules.

Layers, lowest first: envs (the world) <- wavelet_jax.cli (value parsers) <- wavelet_jax.data <-
the models (wavelet_jax.models, wavelets, losses) <- policy definitions and checkpoints
(wavelet_jax.policies, flat, checkpoint, deploy) <- wavelet_jax.train and wavelet_jax.evaluation (which
do not import each other) <- configs <- the command lines (train.py, evaluate.py, wavelet_jax.summary,
bench). Every import counts, also one inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("envs", "wavelet_jax", "configs", "bench")
SCRIPTS = ("train.py", "evaluate.py")

# (module prefix, layer); the longest matching prefix decides.
LAYERS = (
    ("envs", 0),
    ("wavelet_jax.cli", 1),
    ("wavelet_jax.data", 2),
    ("wavelet_jax.models", 3),
    ("wavelet_jax.wavelets", 3),
    ("wavelet_jax.losses", 3),
    ("wavelet_jax.policies", 4),
    ("wavelet_jax.flat", 4),
    ("wavelet_jax.checkpoint", 4),
    ("wavelet_jax.deploy", 4),
    ("wavelet_jax.train", 5),
    ("wavelet_jax.evaluation", 5),
    ("configs", 6),
    ("wavelet_jax.summary", 7),
    ("bench", 7),
    ("train", 7),
    ("evaluate", 7),
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_files(dirs=SOURCES, scripts=SCRIPTS) -> list[Path]:
    files = [p for d in dirs for p in sorted((ROOT / d).rglob("*.py"))]
    return files + [ROOT / s for s in scripts]


def is_project(name: str) -> bool:
    return name.split(".")[0] in {"envs", "wavelet_jax", "configs", "bench", "train", "evaluate"}


# The package itself: it re-exports wavelet_jax.deploy's load_policy (imported on first use).
EXACT = {"wavelet_jax": 4}


def layer(name: str) -> int | None:
    if name in EXACT:
        return EXACT[name]
    best = None
    for prefix, rank in LAYERS:
        if (name == prefix or name.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, rank)
    return None if best is None else best[1]


def known_modules() -> set[str]:
    return {module_name(p) for p in project_files() + project_files(("tests",), ())}


def imports(path: Path, modules: set[str]) -> list[tuple[str, str, int, str]]:
    """(imported module, imported name or '', line, local name) for every project import in ``path``."""
    out = []
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno, a.asname or a.name.split(".")[0]) for a in node.names if is_project(a.name)]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            if not is_project(base):
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                local = a.asname or a.name
                out.append((sub, "", node.lineno, local) if sub in modules else (base, a.name, node.lineno, local))
    return out


def graph() -> dict[str, set[str]]:
    modules = known_modules()
    edges = {}
    for path in project_files():
        me = module_name(path)
        edges[me] = {m for m, _, _, _ in imports(path, modules) if m != me and m in modules}
    return edges


def test_no_import_from_a_lower_layer_to_a_higher_one():
    modules = known_modules()
    bad = []
    for path in project_files():
        me = module_name(path)
        mine = layer(me)
        assert mine is not None, f"{path}: module {me} has no layer in tests/test_layers.py"
        for target, _, line, _ in imports(path, modules):
            theirs = layer(target)
            if theirs is not None and theirs > mine:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {me} (layer {mine}) imports {target} (layer {theirs})")
    assert not bad, "\n".join(bad)


def test_train_and_evaluation_do_not_import_each_other():
    edges = graph()
    bad = [f"{a} imports {b}" for a, targets in edges.items() for b in targets
           for x, y in (("wavelet_jax.train", "wavelet_jax.evaluation"), ("wavelet_jax.evaluation", "wavelet_jax.train"))
           if a.startswith(x) and b.startswith(y)]
    assert not bad, "\n".join(bad)


def test_import_graph_has_no_cycle():
    edges = graph()
    # A package imports its own submodules (its __init__ re-exports them); that is not a cycle.
    edges = {a: {b for b in bs if not b.startswith(a + ".")} for a, bs in edges.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)


def dotted(node) -> str | None:
    """``a.b.c`` for a chain of names and attributes, else None."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def test_no_private_name_is_used_across_modules():
    modules = known_modules()
    bad = []
    for path in project_files() + project_files(("tests",), ()):
        me = module_name(path)
        tree = ast.parse(path.read_text(), str(path))
        aliases = {}  # local name -> the project module it is bound to
        for target, name, line, local in imports(path, modules):
            if name == "":
                # ``import a.b`` binds ``a``; ``import a.b as m`` and ``from a import b`` bind the module itself.
                aliases[local] = target if local != target.split(".")[0] or "." not in target else local
            elif name.startswith("_") and target != me:
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {target}.{name}")
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
                continue
            owner = dotted(node.value)
            if owner is None:
                continue
            head, _, rest = owner.partition(".")
            owner = aliases.get(head, head) + ("." + rest if rest else "")
            if owner in modules and owner != me:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: uses {owner}.{node.attr}")
    assert not bad, "\n".join(bad)
