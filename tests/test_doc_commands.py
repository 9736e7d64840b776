"""The documented commands work as written, from a fresh folder (issue 22, acceptance).

Two checks over README.md and docs/*.md:

1. Every documented `scalablemap ...` command line (in fenced shell blocks, backslash continuations joined, shell
   lines split into their simple commands, a `for` loop's variable taken at its first value; also `python -m
   scalablemap.cli ...` and `torchrun ... -m scalablemap.cli ...`) parses with the real argument parsers
   (`scalablemap.cli.command_parser`, the parser `scalablemap` itself builds). A line with placeholders that
   cannot parse (`scalablemap train ... --set ...`) is listed in PLACEHOLDERS, and the test checks that each
   listed line is still in the docs and still fails, so the list cannot go stale. Inline code spans in prose
   name commands and options; they are not command lines and are not parsed.
2. The cheap blocks are marked as runnable in the docs' source, and run verbatim here.

The runnable convention: an HTML comment alone on the line right before a fenced block,

    <!-- runnable -->            the block runs as written (bash, or python for a ```python block)
    <!-- runnable: server -->    the same, with `scalablemap serve` (the embedded checkpoint) started by this
                                 test; `127.0.0.1:8000` in the block is replaced by that server's address

The runnable blocks of one document run in order, in one fresh temporary folder per document (so a later block
may use what an earlier one wrote), with the test's Python first on PATH. Mark only blocks that take seconds:
the whole file has a time budget (TIME_BUDGET_S) on a 2-core machine.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TIME_BUDGET_S = 180  # every runnable block together
FENCE = re.compile(r"^```(\w*)\s*$")
MARK = re.compile(r"^<!--\s*runnable(?::\s*(\w+))?\s*-->\s*$")
SHELL_LANGS = {"bash", "sh", "shell", "console", ""}
SEPARATORS = {";", "&&", "||", "|", "&", "(", ")", ";;"}
KEYWORDS = {"do", "then", "else", "time", "nohup", "exec"}
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")

# documented lines with placeholders that cannot parse: (document, the command as extracted)
PLACEHOLDERS = {
    (
        "training.md",
        "scalablemap train ... --set use_sgff=false --set optim.lr=2e-4 --set augment.grid_mask=false "
        "--set bev_size=100,50 --set loss_weights.pts=2.5",
    ),
}


# ---------------------------------------------------------------------------------------------------- extraction


def fenced_blocks(text: str):
    """(language, marker or None, first line number, block text) for every fenced block of a Markdown text."""
    lines = text.split("\n")
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        mark = MARK.match(lines[i - 1]) if i > 0 else None
        end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), len(lines))
        marker = (mark.group(1) or "plain") if mark else None
        yield m.group(1), marker, i + 2, "\n".join(lines[i + 1 : end])
        i = end + 1


def _logical_lines(block: str):
    buf = ""
    for raw in block.split("\n"):
        if raw.rstrip().endswith("\\"):
            buf += raw.rstrip()[:-1] + " "
            continue
        yield buf + raw
        buf = ""
    if buf:
        yield buf


def _simple_commands(line: str):
    """The simple commands of a shell line (split at ; && || | &), without redirections and shell keywords."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    lexer.commenters = "#"
    try:
        tokens = list(lexer)
    except ValueError:  # an open quote: a python -c "..." block, not a command line
        return
    cmd: list[str] = []
    skip_next = False
    for tok in [*tokens, ";"]:
        if skip_next:
            skip_next = False
        elif tok in SEPARATORS:
            if cmd:
                yield cmd
            cmd = []
        elif tok in {">", "<", ">>", "2>", "&>"}:
            skip_next = True
        elif not cmd and (tok in KEYWORDS or ASSIGNMENT.match(tok)):
            continue
        else:
            cmd.append(tok)


def scalablemap_argv(cmd: list[str]) -> list[str] | None:
    """The arguments after `scalablemap` (or `-m scalablemap.cli`) of a simple command, else None."""
    if cmd and cmd[0] == "scalablemap":
        return cmd[1:]
    if cmd and cmd[0] in ("torchrun", "python", "python3") and "scalablemap.cli" in cmd:
        i = cmd.index("scalablemap.cli")
        return cmd[i + 1 :] if i > 0 and cmd[i - 1] == "-m" else None
    return None


def documented_commands():
    """(document name, line number, argv) for every documented scalablemap command line."""
    for doc in DOCS:
        text = doc.read_text(encoding="utf-8")
        for lang, _marker, first, block in fenced_blocks(text):
            if lang not in SHELL_LANGS:
                continue
            loop_values: dict[str, str] = {}  # `for row in a b c; do`: $row is checked with its first value
            for line in _logical_lines(block):
                for cmd in _simple_commands(line):
                    if len(cmd) >= 4 and cmd[0] == "for" and cmd[2] == "in":
                        loop_values[cmd[1]] = cmd[3]
                    argv = scalablemap_argv(cmd)
                    if argv is not None:
                        yield doc.name, first, [_expand(a, loop_values) for a in argv]


def _expand(arg: str, values: dict[str, str]) -> str:
    for name, value in values.items():
        arg = arg.replace("${" + name + "}", value).replace("$" + name, value)
    return arg


def parse_problem(argv: list[str]) -> str | None:
    """None when `scalablemap ARGV` parses with the real parsers, else what argparse said."""
    from scalablemap.cli import COMMANDS, command_parser

    if not argv or argv[0] in ("-h", "--help", "--version"):
        return None
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        return f"unknown command {name!r}"
    err = io.StringIO()
    try:
        _module, parser = command_parser(name)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(rest)
    except SystemExit as e:
        return None if e.code == 0 else err.getvalue().strip() or f"exit {e.code}"
    except ModuleNotFoundError as e:
        pytest.skip(f"scalablemap {name} needs {e.name}")
    return None


# ---------------------------------------------------------------------------------------------------- parsing


def test_every_documented_command_line_parses():
    found, failures, skipped = 0, [], set()
    for doc, line_no, argv in documented_commands():
        found += 1
        problem = parse_problem(argv)
        key = (doc, " ".join(["scalablemap", *argv]))
        if key in PLACEHOLDERS:
            if problem is None:
                failures.append(f"{doc}:{line_no}: {key[1]}\n    parses now: take it off PLACEHOLDERS")
            skipped.add(key)
        elif problem is not None:
            failures.append(f"{doc}:{line_no}: {key[1]}\n    {problem}")
    assert found > 40, found  # the extraction finds the docs' commands
    assert not failures, "documented commands that do not parse:\n" + "\n".join(failures)
    assert skipped == PLACEHOLDERS, f"no longer in the docs: {sorted(PLACEHOLDERS - skipped)}"


def test_the_extraction_joins_continuations_and_splits_shell_lines():
    block = "for r in a b; do\n  OMP_NUM_THREADS=1 scalablemap train --preset nano \\\n    --steps 3 &  # c\ndone; wait"
    cmds = [scalablemap_argv(c) for line in _logical_lines(block) for c in _simple_commands(line)]
    assert [c for c in cmds if c] == [["train", "--preset", "nano", "--steps", "3"]]
    assert scalablemap_argv(shlex.split("torchrun --nproc-per-node 2 -m scalablemap.cli eval --data d")) == [
        "eval",
        "--data",
        "d",
    ]
    assert parse_problem(["synth", "--out", "d", "--smaples", "3"]) is not None  # the parsers really check


# ---------------------------------------------------------------------------------------------------- running


def runnable_blocks():
    """(document, line number, language, marker, block) of every block marked runnable."""
    for doc in DOCS:
        for lang, marker, first, block in fenced_blocks(doc.read_text(encoding="utf-8")):
            if marker is not None:
                yield doc, first, lang, marker, block


@pytest.fixture(scope="module")
def server_url():
    """A `scalablemap serve` on a free port with the embedded checkpoint, for `runnable: server` blocks."""
    pytest.importorskip("torch")
    from test_service_e2e import _start, _stop

    from scalablemap.service.testing import free_port, wait_ready

    port = free_port()
    proc = _start(port, "--device", "cpu")
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)
        yield f"127.0.0.1:{port}"
    finally:
        _stop(proc)


def _run_block(folder: Path, lang: str, block: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env.setdefault("SCALABLEMAP_LOG_LEVEL", "WARNING")
    cmd = [sys.executable, "-c", block] if lang == "python" else ["bash", "-e", "-o", "pipefail", "-c", block]
    return subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=TIME_BUDGET_S)


def test_every_runnable_marker_sits_on_a_block():
    for doc in DOCS:
        lines = doc.read_text(encoding="utf-8").split("\n")
        for n, line in enumerate(lines[:-1], start=1):
            if MARK.match(line):
                assert FENCE.match(lines[n]), f"{doc.name}:{n}: a runnable marker must stand right before a fence"


def test_runnable_blocks_run_verbatim_in_a_fresh_folder(tmp_path, request):
    blocks = list(runnable_blocks())
    assert any(doc.name == "README.md" for doc, *_ in blocks), "README.md marks no runnable block"
    t0, timings = time.monotonic(), []
    for doc, line_no, lang, marker, block in blocks:
        assert lang in ("bash", "python"), f"{doc.name}:{line_no}: a runnable block must be bash or python"
        assert marker in ("plain", "server"), f"{doc.name}:{line_no}: unknown marker runnable: {marker}"
        if marker == "server":
            block = block.replace("127.0.0.1:8000", request.getfixturevalue("server_url"))
        folder = tmp_path / doc.stem
        folder.mkdir(exist_ok=True)
        t = time.monotonic()
        res = _run_block(folder, lang, block)
        timings.append(f"{doc.name}:{line_no} {time.monotonic() - t:.1f} s")
        assert res.returncode == 0, (
            f"{doc.name}:{line_no} failed ({res.returncode}):\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
        )
    took = time.monotonic() - t0
    print("runnable blocks:", "; ".join(timings), f"; {took:.0f} s in all")
    assert took < TIME_BUDGET_S, f"runnable blocks took {took:.0f} s: {timings}"
