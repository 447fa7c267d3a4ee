"""The layering of DESIGN.md, enforced: which part of the package may import which (read from every module's
imports with `ast`), and no import of the package's own modules inside a function (imports stand at the top of
their module, so the graph below is the whole graph).

The table mirrors DESIGN.md's "Which part may import which" (and the README's architecture section):

    tokens.py, io/       <- everything (import nothing else of the package)
    tokenizers/          -> tokens, io
    model/               -> tokens
    objectives/          -> tokens, tokenizers, model
    data/                -> tokens, tokenizers, io
    train/               -> model, objectives, data, tokenizers, io
    inference/           -> model, objectives, tokenizers, io
    envs/mjx_libero/     -> nothing of the package
    eval/                -> envs, inference, io
    rl/                  -> inference, envs, train, io
    convert/             -> model, tokens, io
    recipes/             -> any part below it
"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "dynin_jax"
COMMON = {"tokens", "io"}
ALLOWED = {
    "tokens": set(), "io": set(), "versions": set(),
    "tokenizers": COMMON,
    "model": {"tokens"},
    "objectives": COMMON | {"tokenizers", "model"},
    "data": COMMON | {"tokenizers"},
    "train": COMMON | {"model", "objectives", "data", "tokenizers"},
    "inference": COMMON | {"model", "objectives", "tokenizers"},
    "envs": set(),
    "eval": COMMON | {"envs", "inference"},
    "rl": COMMON | {"inference", "envs", "train"},
    "convert": COMMON | {"model"},
    "recipes": COMMON | {"tokenizers", "model", "objectives", "data", "train", "inference", "envs", "eval", "rl",
                         "convert"},
}
# third-party modules a function may import lazily: optional extras, and what only a GPU or a benchmark needs
LAZY_OK = {"torch", "warp", "mujoco_warp"}


def _part(module: str) -> str:
    """'dynin_jax.train.loop' -> 'train'; 'dynin_jax.tokens' -> 'tokens'."""
    return module.split(".")[1]


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        yield name, path, ast.parse(path.read_text(), filename=str(path))


def _imported(node, module: str, is_pkg: bool) -> list[str]:
    """The package modules an Import / ImportFrom names (relative imports resolved)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.startswith("dynin_jax")]
    if node.level:
        base = module.split(".")
        base = base if is_pkg else base[:-1]
        base = base[:len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    return [target] if target.startswith("dynin_jax") else []


def _imports(tree, module: str, is_pkg: bool):
    """(package modules imported at module level, package imports inside functions as (line, target))."""
    top, inner = [], []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        targets = _imported(node, module, is_pkg)
        top.extend(targets)
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    inner += [(node.lineno, t) for t in _imported(node, module, is_pkg)]
    return top, inner


MODULES = list(_modules())


def test_every_part_is_in_the_table():
    parts = {_part(name) for name, _, _ in MODULES if name != "dynin_jax"}
    assert parts <= set(ALLOWED), f"parts without a row in the import table: {sorted(parts - set(ALLOWED))}"


def test_parts_import_only_what_the_table_allows():
    bad = []
    for name, path, tree in MODULES:
        if name == "dynin_jax":
            continue
        part = _part(name)
        top, _ = _imports(tree, name, path.name == "__init__.py")
        for target in top:
            other = _part(target) if target != "dynin_jax" else None
            if other is not None and other != part and other not in ALLOWED[part]:
                bad.append(f"{name} imports {target} ({part} -> {other})")
    assert not bad, "imports the DESIGN.md table does not allow:\n" + "\n".join(sorted(set(bad)))


def test_no_package_import_inside_a_function():
    bad = []
    for name, path, tree in MODULES:
        _, inner = _imports(tree, name, path.name == "__init__.py")
        bad += [f"{path.relative_to(PACKAGE.parent)}:{line} imports {t} inside a function" for line, t in inner]
    assert not bad, "imports of the package inside functions (move them to the top):\n" + "\n".join(bad)


@pytest.mark.parametrize("name,expected", [("dynin_jax.train.loop", "train"), ("dynin_jax.tokens", "tokens")])
def test_part_names(name, expected):
    assert _part(name) == expected
