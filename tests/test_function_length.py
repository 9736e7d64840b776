"""Every function of the project's code fits on a screen: at most 60 lines from its `def` to its last line.

Counted for every function and method in src/, model/, service/ and client/ (nested functions and argparse
builders included; a nested function counts inside its parent too, so splitting means making stages, not
nesting them). `EXEMPT` lists the exceptions, each with its reason; an exemption that is no longer needed fails
the test (those marked "being split by its owner this round" are pruned by hand once their owners land), so
the list only shrinks.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("src", "model", "service", "client")
MAX_LINES = 60

_OWNER = "being split by its owner this round"
# (path relative to the repository root, qualified name) -> reason
EXEMPT: dict[tuple[str, str], str] = {
    ("client/label.py", "label_manifest"): _OWNER,
    ("client/label.py", "add_arguments"): _OWNER,
    ("service/parsing.py", "read_multipart"): _OWNER,
    ("service/parsing.py", "decode_image"): _OWNER,
    ("src/scalablemap/fleet/engine.py", "label_manifest_ray"): _OWNER,
    ("src/scalablemap/fleet/engine.py", "_run"): _OWNER,
    ("src/scalablemap/fleet/engine.py", "_run.run_window"): _OWNER,
    ("src/scalablemap/fleet/cli.py", "main"): _OWNER,
    ("src/scalablemap/data/synth.py", "random_scene"): _OWNER,
    ("src/scalablemap/evaluation/chamfer.py", "evaluate"): _OWNER,
    ("src/scalablemap/data/town_cli.py", "generate_town"): _OWNER,
}


def functions(path: Path):
    """(qualified name, lines from `def` to the last line) of every function in `path`, nested ones included."""

    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                yield name, child.end_lineno - child.lineno + 1
                yield from walk(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                yield from walk(child, prefix + child.name + ".")
            else:
                yield from walk(child, prefix)

    yield from walk(ast.parse(path.read_text(encoding="utf-8")), "")


def lengths() -> dict[tuple[str, str], int]:
    out = {}
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for name, n in functions(path):
                out[(rel, name)] = max(n, out.get((rel, name), 0))
    return out


def test_every_function_fits_on_a_screen():
    found = lengths()
    long = {key: n for key, n in found.items() if n > MAX_LINES and key not in EXEMPT}
    assert not long, "\n".join(
        f"{path}: {name} is {n} lines (at most {MAX_LINES}); split it by stage" for (path, name), n in long.items()
    )


def test_every_exemption_is_still_needed_and_says_why():
    found = lengths()
    for key, reason in EXEMPT.items():
        assert reason.strip(), f"{key}: an exemption needs its reason"
        if reason == _OWNER:  # work in progress in another file: the lead prunes these once the owners land
            continue
        assert key in found, f"{key}: no such function any more; drop the exemption"
        assert found[key] > MAX_LINES, f"{key}: now {found[key]} lines; drop the exemption"


def test_the_count_covers_nested_functions_and_methods(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "class A:\n"
        "    def f(self):\n"
        "        def g():\n"
        "            x = 1\n"
        "            return x\n"
        "        return g\n"
        "async def h():\n"
        "    pass\n"
    )
    assert dict(functions(src)) == {"A.f": 5, "A.f.g": 3, "h": 2}
