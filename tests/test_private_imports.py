"""Packages talk through public names (issue 21, item 1): no module imports another package's underscored names.

A package here is a subpackage of `scalablemap` (model, service, client, data, evaluation, training, fleet,
bench, formats, maps, ...) or the core itself (the modules directly in `src/scalablemap/`). Inside one package
anything goes; across packages, every import of the project's code is checked with `ast`:

- `from scalablemap.x import _y` (an underscored name of another package),
- `from scalablemap.x._y import z` and `import scalablemap.x._y` (a name from an underscored module),
- `m._y` where `m` is a module of another package bound by an import (`import scalablemap.x as m`,
  `from scalablemap import geo`).

Dunder names (`__version__`) are public. What is left is listed below with its reason.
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
CORE = "scalablemap"

# (file, what it imports) -> why it may. Core helper modules meant for every package keep their underscored
# module names; the rest is being fixed elsewhere and is pruned as it lands.
MAINTENANCE = "being fixed in the maintenance pass"
ALLOWED: dict[tuple[str, str], str] = {}
CORE_HELPERS = {
    "scalablemap._extras": "core helper meant for every package: the optional-extra checks (require, MissingDependency)",
    "scalablemap._malloc": "core helper meant for every package: the allocator tuning the torch commands call first",
}


def source_files() -> list[tuple[Path, str]]:
    out = []
    for folder, package in FOLDERS.items():
        base = ROOT / folder
        for path in sorted(base.rglob("*.py")):
            parts = [p for p in path.relative_to(base).with_suffix("").parts if p != "__init__"]
            out.append((path, ".".join([package, *parts])))
    return out


MODULES = {m for _, m in source_files()}


def package_of(module: str) -> str:
    """The package a `scalablemap...` module belongs to: `scalablemap.<sub>` for a subpackage, else the core."""
    parts = module.split(".")
    if len(parts) > 2 or (len(parts) == 2 and module in MODULES and _is_package(module)):
        return ".".join(parts[:2])
    return CORE


def _is_package(module: str) -> bool:
    sub = module.split(".", 1)[1]
    return any((ROOT / folder / sub / "__init__.py").is_file() for folder in FOLDERS) or sub in (
        "model",
        "service",
        "client",
    )


def private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _resolve(node: ast.ImportFrom, module: str, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _private_part(target: str, own: str) -> str | None:
    """The first underscored component of `target` that lies outside the importer's package `own`."""
    parts = target.split(".")
    for i, part in enumerate(parts):
        if private(part) and not ".".join(parts[: i + 1]).startswith(own + "."):
            return ".".join(parts[: i + 1])
    return None


def violations_of(path: Path, module: str) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    own = package_of(module)
    found: list[tuple[int, str]] = []
    bound: dict[str, str] = {}  # local name -> a module of another package

    def other(target: str) -> bool:
        return target.split(".")[0] == "scalablemap" and package_of(target) != own

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if other(a.name) and (bad := _private_part(a.name, own)):
                    found.append((node.lineno, bad))
                if a.asname and other(a.name):
                    bound[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(node, module, path.name == "__init__.py")
            if not other(target):
                continue
            if bad := _private_part(target, own):
                found.append((node.lineno, bad))
            for a in node.names:
                full = f"{target}.{a.name}"
                if private(a.name):
                    found.append((node.lineno, full))
                elif full in MODULES:
                    bound[a.asname or a.name] = full
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound:
            if private(node.attr):
                found.append((node.lineno, f"{bound[node.value.id]}.{node.attr}"))
        elif isinstance(node, ast.Attribute) and (dotted := _dotted(node)) and other(dotted):
            if (bad := _private_part(dotted, own)) and bad.count(".") == dotted.count("."):
                found.append((node.lineno, bad))  # `scalablemap.x._y` spelled out after `import scalablemap.x`
    return found


def _dotted(node: ast.Attribute) -> str | None:
    parts = [node.attr]
    while isinstance(node.value, ast.Attribute):
        node = node.value
        parts.append(node.attr)
    if isinstance(node.value, ast.Name):
        return ".".join([node.value.id, *reversed(parts)])
    return None


def reason_for(rel: str, what: str) -> str | None:
    for helper, why in CORE_HELPERS.items():
        if what == helper or what.startswith(helper + "."):
            return why
    return ALLOWED.get((rel, what))


def violations() -> list[str]:
    bad = []
    for path, module in source_files():
        rel = str(path.relative_to(ROOT))
        for line, what in violations_of(path, module):
            if reason_for(rel, what) is None:
                bad.append(f"{rel}:{line}: imports {what}")
    return sorted(set(bad))


def test_no_module_imports_another_packages_underscored_names():
    bad = violations()
    assert not bad, "imports of another package's underscored names (make them public):\n" + "\n".join(bad)


def test_the_checker_sees_each_form(tmp_path):
    """The checker itself: each form of reach-in is found, and imports inside one package are not."""
    f = tmp_path / "probe.py"
    f.write_text(
        "import scalablemap.client._base\n"
        "import scalablemap.geo as geo\n"
        "from scalablemap.client._errors import MapClientError\n"
        "from scalablemap.geo import _require_pyproj, parse_origin\n"
        "from scalablemap import labelfolder\n"
        "from scalablemap.fleet import stages\n"
        "from ._helpers import x\n"
        "geo._transformer(0, 0)\n"
        "labelfolder._ok_lines(None)\n"
        "stages._cfg('{}')\n"
        "import scalablemap.model\n"
        "scalablemap.model._private_helper()\n"
    )
    found = {what for _, what in violations_of(f, "scalablemap.fleet.probe")}
    assert found == {
        "scalablemap.client._base",
        "scalablemap.client._errors",
        "scalablemap.geo._require_pyproj",
        "scalablemap.geo._transformer",
        "scalablemap.labelfolder._ok_lines",
        "scalablemap.model._private_helper",
    }  # `from ._helpers` and `stages._cfg` are the importer's own package
    assert package_of("scalablemap.geo") == CORE and package_of("scalablemap.client.label") == "scalablemap.client"
    assert package_of("scalablemap.formats.geojson") == "scalablemap.formats"


def test_every_exemption_is_still_needed():
    """An exemption whose import is gone is removed from the list (the list says what is left, nothing more);
    the maintenance pass's entries are pruned by whoever lands it."""
    seen = set()
    for path, module in source_files():
        rel = str(path.relative_to(ROOT))
        seen |= {(rel, what) for _, what in violations_of(path, module)}
    stale = sorted(k for k, why in ALLOWED.items() if k not in seen and why != MAINTENANCE)
    assert not stale, f"exemptions no longer needed: {stale}"
