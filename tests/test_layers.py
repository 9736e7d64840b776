"""The dependency direction of docs/architecture.md ("Layers"), checked on every import in the tree.

Every `import` and `from ... import` (module level or inside a function, relative ones resolved) of each source
file is classified by layer; an import that the table below does not allow fails with the file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {
    "src/scalablemap": "scalablemap",
    "model": "scalablemap.model",
    "service": "scalablemap.service",
    "client": "scalablemap.client",
}

# layer -> the layers it may import (itself included)
ALLOWED = {
    "core": {"core"},
    "client": {"core", "client"},
    "model": {"core", "model"},
    "service": {"core", "model", "service"},
    "data": {"core", "model", "data"},
    "evaluation": {"core", "model", "data", "evaluation"},
    "training": {"core", "model", "data", "training"},
    "fleet": {"core", "client", "model", "fleet"},
    "maps": {"core", "evaluation", "maps"},
    "bench": {"core", "model", "service", "client", "data", "maps", "bench"},
    "cli": {"core", "model", "service", "client", "data", "evaluation", "training", "fleet", "maps", "bench", "cli"},
}
SUBLAYERS = ("service", "client", "model", "training", "evaluation", "data", "fleet", "maps", "bench", "cli")


def layer_of(module: str) -> str | None:
    """The layer of a `scalablemap...` module name (None for third-party modules)."""
    parts = module.split(".")
    if parts[0] != "scalablemap":
        return None
    if len(parts) > 1 and parts[1] in SUBLAYERS:
        return parts[1]
    return "core"


def source_files() -> list[tuple[Path, str]]:
    """(file, its module name) for every source file of the package."""
    out = []
    for folder, package in FOLDERS.items():
        base = ROOT / folder
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if folder == "src/scalablemap" and parts and parts[0] in ("model", "service", "client"):
                continue  # not there, but never double-count
            out.append((path, ".".join([package, *parts])))
    return out


def imports_of(path: Path, module: str) -> list[tuple[int, str]]:
    is_pkg = path.name == "__init__.py"
    package = module if is_pkg else module.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target))
    return found


def violations() -> list[str]:
    bad = []
    for path, module in source_files():
        own = layer_of(module)
        for line, target in imports_of(path, module):
            other = layer_of(target)
            if other is not None and other not in ALLOWED[own]:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {own} imports {target} ({other})")
    return bad


def test_imports_follow_the_layer_rules():
    bad = violations()
    assert not bad, "imports against docs/architecture.md 'Layers':\n" + "\n".join(bad)


def test_the_checker_sees_imports():
    """The checker itself: it finds the known imports (so an empty violation list means something)."""
    files = {m: p for p, m in source_files()}
    assert "scalablemap.service.app" in files and "scalablemap.client.label" in files
    targets = {t for _, t in imports_of(files["scalablemap.service.predict"], "scalablemap.service.predict")}
    assert "scalablemap.service.batcher" in targets  # a relative import, resolved
    assert layer_of("scalablemap.geometry") == "core" and layer_of("scalablemap.service.app") == "service"
    assert layer_of("numpy") is None


def test_the_rule_is_written_down():
    text = (ROOT / "docs" / "architecture.md").read_text()
    assert "## Layers" in text
    for layer in ALLOWED:
        assert f"`{layer}`" in text, f"docs/architecture.md 'Layers' does not describe {layer}"
