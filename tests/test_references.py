"""The project owns its references.

- Prose (every Markdown file; the comments and docstrings of every Python file) names only files that exist in
  the repository. A path resolves against the repository root, against the citing file's folder, or through the
  package-dir mapping of pyproject.toml (`scalablemap/model/...` is `model/...`); a bare file name resolves to any
  file of that name in the repository. Paths that leave the repository never resolve. URLs are not paths. A path
  that a command in the same file writes (the value of `--json`, `--out`, `--save-predictions`) is that command's
  output, not a repository file, wherever the file names it.
- No prose cites the numbered list of oddities or the section signs of notes that live outside the repository; known
  behaviours of the official implementation are cited by their docs/official-differences.md id (OD-nn).
- Every OD id cited anywhere is defined in docs/official-differences.md, the summary table lists exactly the
  defined ids, and every code name and every `tests/...::test_name` listed there exists.
- A backticked dotted name that starts with the package name, in any prose, names a module or an attribute.
"""

from __future__ import annotations

import ast
import io
import os
import re
import tokenize
import tomllib
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DIFFERENCES = ROOT / "docs" / "official-differences.md"

SKIP_DIRS = {"build", "dist", "__pycache__", "node_modules"}

# File names that prose may mention although no such file is in the repository, each with the reason.
ALLOWED_NAMES = {
    "dataset.json": "written into a dataset folder by `scalablemap synth` / `convert-nuscenes` (docs/dataset-format.md)",
    "calib.json": "the caller's own calibration file in request examples",
    "openapi.json": "the service's route GET /openapi.json, not a file",
    "model.py": "a Python model of the user's own Triton model repository (docs/export.md's recipe)",
    "scalablemap.json": "the extra file inside an exported .pt2 that holds its metadata (model/export.py)",
    "scene_eval.py": "GlobalMapNet's public evaluator, named in docs/maps.md as the protocol's source",
}

# Backticked `scalablemap.*` names in prose that are not modules or attributes, each with the reason.
ALLOWED_DOTTED = {
    "scalablemap.access": "the access logger's name (docs/service.md, Logs)",
    "scalablemap.batch.id": "a span attribute's name (docs/service.md, Tracing)",
    "scalablemap.json": "the extra file inside an exported .pt2 that holds its metadata (model/export.py)",
    "scalablemap.preset": "an ONNX metadata_props key of an exported model (docs/export.md)",
    "scalablemap.checkpoint_sha256": "an ONNX metadata_props key of an exported model (docs/export.md)",
    "scalablemap.precision": "an ONNX metadata_props key of an exported model: fp32 or int8 (docs/export.md)",
    "scalablemap.batch.size": "a span attribute's name (docs/service.md, Tracing)",
    "scalablemap.request_id": "a span attribute's name (docs/service.md, Tracing)",
    "scalablemap.x._y": "tests/test_private_imports.py's made-up example of a reach-in spelled out in full",
}

# Names of notes that never shipped with the project; citing them points a reader at nothing.
EXTERNAL_NOTES = ("official-scalablemap", "eval-protocol", "nuscenes-rig", "serving-notes", "style.md")

PATH_RE = re.compile(r"(?<![\w./-])((?:\.{1,2}/|/)?(?:[\w.-]+/)*[\w.-]*\w\.(?:md|py|json|yaml|yml|sh))(?![\w/-])")
QUIRK_RE = re.compile(r"(?i:\bquirks?\b)|\bQ\d{1,2}\b")
# A documented command's output option and the path it writes: that path is made by running the command, so
# neither it nor another mention of it in the same file names a repository file.
OUTPUT_RE = re.compile(r"--(?:json|out|save-predictions)[ =]([^\s\]`'\";,)]+)")
OD_RE = re.compile(r"\bOD-(\d+)\b")
OD_HEADING_RE = re.compile(r"^### (OD-\d+): ", re.MULTILINE)
OD_TABLE_RE = re.compile(r"^\| (OD-\d+) \|", re.MULTILINE)


def _skipped(rel: Path) -> bool:
    return any(p in SKIP_DIRS or p.startswith(".") or p.endswith(".egg-info") for p in rel.parts[:-1])


@lru_cache(maxsize=1)
def repo_files() -> tuple[Path, ...]:
    """Every file of the working tree, outside build outputs, caches and hidden folders."""
    out = []
    for p in ROOT.rglob("*"):
        rel = p.relative_to(ROOT)
        if p.is_file() and not _skipped(rel):
            out.append(p)
    return tuple(sorted(out))


@lru_cache(maxsize=1)
def repo_basenames() -> frozenset[str]:
    return frozenset(p.name for p in repo_files())


@lru_cache(maxsize=1)
def package_dirs() -> dict[str, str]:
    """pyproject's package-dir as path prefixes: {"scalablemap/model": "model", "scalablemap": "src/scalablemap"}."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mapping = data["tool"]["setuptools"]["package-dir"]
    return {k.replace(".", "/"): v for k, v in mapping.items()}


def source_files() -> list[Path]:
    return [p for p in repo_files() if p.suffix in (".py", ".md")]


def prose_chunks(path: Path, text: str | None = None) -> list[tuple[int, str]]:
    """(line, text) of the prose of a file: all of a Markdown file; comments and docstrings of a Python file."""
    text = path.read_text(encoding="utf-8") if text is None else text
    if path.suffix != ".py":
        return [(1, text)]
    chunks = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            chunks.append((tok.start[0], tok.string))
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    chunks.append((body[0].lineno, body[0].value.value))
    return chunks


def _inside_repo(p: Path) -> bool:
    try:
        p.resolve().relative_to(ROOT)
    except ValueError:
        return False
    return True


def path_exists(name: str, citing_file: Path) -> bool:
    """Whether a path-like name in the prose of `citing_file` names a file of the repository."""
    if Path(name).name in ALLOWED_NAMES:
        return True
    if "/" not in name:
        return name in repo_basenames() or (citing_file.parent / name).exists()
    candidates = [ROOT / name, citing_file.parent / name]
    for prefix, folder in sorted(package_dirs().items(), key=lambda kv: -len(kv[0])):
        if name.startswith(prefix + "/"):
            candidates.append(ROOT / folder / name[len(prefix) + 1 :])
            break
    return any(not Path(name).is_absolute() and _inside_repo(c) and c.exists() for c in candidates)


def missing_paths(path: Path, text: str | None = None) -> list[str]:
    """'file:line: name' for every path-like name in the file's prose that does not resolve.

    A path that the file's commands write (the value of `--json`, `--out` or `--save-predictions`) is not looked up.
    """
    bad = []
    chunks = prose_chunks(path, text)
    outputs = {m.group(1) for _, chunk in chunks for m in OUTPUT_RE.finditer(chunk)}
    for line, chunk in chunks:
        for m in PATH_RE.finditer(chunk):
            if m.group(1) in outputs:
                continue  # written by a command the file documents
            start = chunk.rfind(" ", 0, m.start()) + 1
            word = chunk[start : m.end()]
            if "://" in word or word.lstrip("(<[`'\"").startswith("www."):
                continue  # part of a URL
            if not path_exists(m.group(1), path):
                at = line + chunk.count("\n", 0, m.start())
                bad.append(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{at}: {m.group(1)}")
    return bad


def external_citations(path: Path, text: str | None = None) -> list[str]:
    """'file:line: what' for prose citing notes outside the project (their numbered list, section signs, names)."""
    bad = []
    for line, chunk in prose_chunks(path, text):
        lowered = chunk.lower()
        hits = [(m.start(), m.group(0)) for m in QUIRK_RE.finditer(chunk)]
        hits += [(m.start(), name) for name in EXTERNAL_NOTES for m in re.finditer(re.escape(name), lowered)]
        hits += [(m.start(), m.group(0)) for m in re.finditer("\u00a7", chunk)]
        for pos, hit in sorted(hits):
            at = line + chunk.count("\n", 0, pos)
            bad.append(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{at}: {hit!r}")
    return bad


def defined_ids() -> list[str]:
    return OD_HEADING_RE.findall(DIFFERENCES.read_text(encoding="utf-8"))


# ----------------------------------------------------------------------------------------------------------------
# the checker itself
# ----------------------------------------------------------------------------------------------------------------


def test_checker_flags_missing_and_outside_paths_and_passes_real_ones(tmp_path):
    here = ROOT / "docs" / "example.md"  # not created: only its folder matters
    text = "\n".join(
        [
            "see docs/architecture.md and ../README.md and service.md",  # root, relative, same folder
            "scalablemap/model/inference.py and scalablemap/assets/nuscenes_rig.json",  # package-dir mapping
            "see https://example.org/a/missing.md and (https://example.org/x.py)",  # URLs
            "a dataset folder holds DIR/dataset.json",  # allow-listed generated file
            "scalablemap eval --data demo --json demo-scores.json; demo-scores.json holds the mAP",  # an output
            "scalablemap map diff --out=made/changes.json [--json made/score.json]",  # outputs, both spellings
            "but run/scores.json is read by nothing that writes it",
            "not here: docs/nowhere.md, ../shared/reference/notes.md, /etc/hostname.sh",
        ]
    )
    bad = [b.rsplit(": ", 1)[1] for b in missing_paths(here, text)]
    assert bad == ["run/scores.json", "docs/nowhere.md", "../shared/reference/notes.md", "/etc/hostname.sh"]


def test_checker_rejects_a_path_that_exists_outside_the_repository(tmp_path):
    outside = tmp_path / "note.md"
    outside.write_text("x")
    assert not path_exists(str(outside), ROOT / "README.md")
    assert not path_exists(os.path.relpath(outside, ROOT), ROOT / "README.md")


def test_checker_reads_only_comments_and_docstrings_of_python():
    src = '"""Module doc: docs/gone.md."""\nx = "data/made_at_runtime.json"  # comment: gone.py\n'
    bad = [b.rsplit(": ", 1)[1] for b in missing_paths(ROOT / "tests" / "fake.py", src)]
    assert sorted(bad) == ["docs/gone.md", "gone.py"]  # the code string is not prose
    hits = external_citations(ROOT / "tests" / "fake.py", '"""Keeps quirk Q7 (notes \u00a711)."""\nq7 = 1\n')
    assert [h.rsplit(": ", 1)[1] for h in hits] == ["'quirk'", "'Q7'", "'\u00a7'"]


# ----------------------------------------------------------------------------------------------------------------
# the repository
# ----------------------------------------------------------------------------------------------------------------


def test_prose_names_only_files_in_the_repository():
    bad = [b for p in source_files() for b in missing_paths(p)]
    assert not bad, "names of files that are not in the repository:\n" + "\n".join(bad)


def test_no_citations_of_notes_outside_the_project():
    files = [p for p in source_files() if p != DIFFERENCES]
    bad = [b for p in files for b in external_citations(p)]
    assert not bad, "cite docs/official-differences.md ids (OD-nn) instead:\n" + "\n".join(bad)


def test_differences_ids_are_unique_and_listed_in_the_table():
    ids = defined_ids()
    assert ids, "docs/official-differences.md defines no OD ids"
    assert len(ids) == len(set(ids)), "duplicate OD ids"
    assert ids == sorted(ids, key=lambda s: int(s[3:])), "OD entries out of order"
    table = OD_TABLE_RE.findall(DIFFERENCES.read_text(encoding="utf-8"))
    assert table == ids, "the summary table must list exactly the defined entries, in order"


def test_every_cited_id_is_defined():
    ids = set(defined_ids())
    bad = []
    for p in repo_files():
        if p.suffix not in (".py", ".md", ".toml", ".sh", ".yaml", ".yml"):
            continue
        text = p.read_text(encoding="utf-8", errors="replace")
        for m in OD_RE.finditer(text):
            if f"OD-{m.group(1)}" not in ids:
                bad.append(f"{p.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1}: {m.group(0)}")
    assert not bad, "OD ids not defined in docs/official-differences.md:\n" + "\n".join(bad)


def _module_file(dotted: list[str]) -> Path | None:
    rel = "/".join(dotted)
    for prefix, folder in sorted(package_dirs().items(), key=lambda kv: -len(kv[0])):
        if rel == prefix or rel.startswith(prefix + "/"):
            base = ROOT / folder / rel[len(prefix) + 1 :] if rel != prefix else ROOT / folder
            for cand in (base / "__init__.py", base.with_suffix(".py")):
                if cand.is_file():
                    return cand
            return None
    return None


def _defined_names(body: list[ast.stmt]) -> set[str]:
    names = set()
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def name_exists(dotted_name: str) -> bool:
    """Whether scalablemap.<package>.<module>[.<attr>[.<member>]] exists, read from the source (nothing is imported)."""
    parts = dotted_name.split(".")
    for i in range(len(parts), 0, -1):
        mod = _module_file(parts[:i])
        if mod is None:
            continue
        rest = parts[i:]
        if not rest:
            return True
        tree = ast.parse(mod.read_text(encoding="utf-8"))
        if rest[0] not in _defined_names(tree.body):
            return False
        if len(rest) == 1:
            return True
        cls = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == rest[0]]
        return len(rest) == 2 and bool(cls) and rest[1] in _defined_names(cls[0].body)
    return False


def test_names_listed_in_the_differences_exist():
    text = DIFFERENCES.read_text(encoding="utf-8")
    names = sorted(set(re.findall(r"`(scalablemap(?:\.\w+)+)`", text)))
    assert names, "the differences list no code locations"
    bad = [n for n in names if not name_exists(n)]
    tests = sorted(set(re.findall(r"`(tests/[\w/]+\.py)::(\w+)`", text)))
    for path, func in tests:
        f = ROOT / path
        if not f.is_file() or func not in _defined_names(ast.parse(f.read_text(encoding="utf-8")).body):
            bad.append(f"{path}::{func}")
    assert not bad, "docs/official-differences.md names code that does not exist:\n" + "\n".join(bad)


def test_every_difference_says_where_it_lives():
    text = DIFFERENCES.read_text(encoding="utf-8")
    sections = re.split(r"^### ", text, flags=re.MULTILINE)[1:]
    missing = [s.split(":", 1)[0] for s in sections if "**Where.**" not in s]
    assert not missing, f"entries without a **Where.** line: {missing}"


def test_prose_names_only_code_that_exists():
    """A backticked dotted name of the package in any docstring, comment or Markdown file exists."""
    bad = []
    for p in source_files():
        for line, chunk in prose_chunks(p):
            for m in re.finditer(r"`(scalablemap(?:\.\w+)+)", chunk):
                if m.group(1) not in ALLOWED_DOTTED and not name_exists(m.group(1)):
                    bad.append(f"{p.relative_to(ROOT)}:{line + chunk.count(chr(10), 0, m.start())}: {m.group(1)}")
    assert not bad, "names of modules or attributes that do not exist:\n" + "\n".join(bad)


@pytest.mark.parametrize("name", sorted(ALLOWED_NAMES))
def test_allowed_names_are_not_in_the_repository(name):
    """An allow-listed name that appears as a real file would hide a wrong path to it: keep the list honest."""
    assert name not in repo_basenames(), f"{name} is in the repository now: drop it from ALLOWED_NAMES"
