"""Every function of the project's code fits on a screen: at most 60 lines from its `def` to its last line.

Counted for every function and method in src/, model/, service/ and client/ (nested functions and argparse
builders included; a nested function counts inside its parent too, so splitting means making stages, not
nesting them). `EXEMPT` lists the exceptions, each with its reason; an exemption that is no longer needed fails
the test, and so does a reason that is a placeholder ("being split this round") rather than a reason, so the list
only shrinks.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("src", "model", "service", "client")
MAX_LINES = 60

# (path relative to the repository root, qualified name) -> why it stays long. Empty: every function fits.
EXEMPT: dict[tuple[str, str], str] = {}

# A reason must say why the function stays long, not that someone is still working on it.
PLACEHOLDERS = ("being split", "by its owner", "this round", "todo", "tbd", "for now", "later")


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


def exemption_problems(exempt: dict[tuple[str, str], str], found: dict[tuple[str, str], int]) -> list[str]:
    """What is wrong with each exemption: no reason, a placeholder for a reason, or no longer needed."""
    problems = []
    for key, reason in exempt.items():
        stale = [p for p in PLACEHOLDERS if p in reason.lower()]
        if not reason.strip():
            problems.append(f"{key}: an exemption needs its reason")
        elif stale:
            problems.append(f"{key}: {reason!r} is a placeholder ({stale[0]!r}), not a reason; split it or say why")
        if key not in found:
            problems.append(f"{key}: no such function any more; drop the exemption")
        elif found[key] <= MAX_LINES:
            problems.append(f"{key}: now {found[key]} lines; drop the exemption")
    return problems


def test_every_exemption_is_still_needed_and_says_why():
    problems = exemption_problems(EXEMPT, lengths())
    assert not problems, "\n".join(problems)


def test_stale_exemptions_are_reported():
    found = {("a.py", "long"): MAX_LINES + 1, ("a.py", "short"): MAX_LINES}
    assert exemption_problems({("a.py", "long"): "a generated table that reads best whole"}, found) == []
    problems = exemption_problems(
        {
            ("a.py", "long"): "being split by its owner this round",
            ("a.py", "short"): "a generated table",
            ("a.py", "gone"): "a generated table",
            ("b.py", "long"): " ",
        },
        {**found, ("b.py", "long"): MAX_LINES + 5},
    )
    assert [p.split(":")[0] for p in problems] == [
        "('a.py', 'long')",
        "('a.py', 'short')",
        "('a.py', 'gone')",
        "('b.py', 'long')",
    ]
    assert "placeholder" in problems[0] and "now 60 lines" in problems[1] and "no such function" in problems[2]
    assert "needs its reason" in problems[3]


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
