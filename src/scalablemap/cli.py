"""The `scalablemap` command line: one entry point, lazily imported subcommands.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `main(args) -> int`.
Only the chosen subcommand's module is imported, so torch-free commands (`label`, `render`, eval of a
prediction file) work with the base install. Usage errors are one sentence on stderr with exit status 2
(`CommandParser`); each command checks its paths and values before it starts work, with the same status, in
the same form (`scalablemap.console.error_line`).

Dispatch is argparse's, in two steps and never by reading argv: the top parser takes the command's name and
hands it the rest; the command builds one parser (with a second implementation's options, `VARIANTS`) and
parses once; the parsed arguments choose what runs (`label --engine ray`: the fleet; `render --map`: a map).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass

from scalablemap.console import error_line, usage_error

# name -> (module, one-line help, the extra it needs; None = the base install)
COMMANDS: dict[str, tuple[str, str, str | None]] = {
    "serve": ("scalablemap.service.cli", "run the HTTP inference service", "serve"),
    "info": ("scalablemap.model.info", "model summary of a preset (and checkpoint)", "model"),
    "export": ("scalablemap.training.export_cli", "write the network as ONNX or a torch.export program", "model"),
    "synth": ("scalablemap.data.synth_cli", "generate synthetic surround-view scenes", None),
    "convert-nuscenes": ("scalablemap.data.nuscenes", "convert nuScenes + map expansion to a manifest", None),
    "train": ("scalablemap.training.cli", "train a preset on a manifest dataset", "model"),
    "eval": ("scalablemap.evaluation.cli", "chamfer-distance AP (MapTR protocol)", None),
    "label": ("scalablemap.client.label", "label a manifest through one or more servers", None),
    "render": ("scalablemap.client.render_cli", "draw a prediction (BEV, cameras, ground truth) to PNG", None),
    "map": ("scalablemap.maps.cli", "one map from many frames' labels: build, eval, diff (map frame + WGS 84)", "geo"),
    "bench": ("scalablemap.bench.cli", "benchmarks: model speed and HTTP serving", "model"),
}


@dataclass(frozen=True)
class Variant:
    """A second implementation of a command, chosen by the command's parsed arguments (never by reading argv)."""

    module: str
    extra: str | None
    applies: Callable[[argparse.Namespace], bool]
    # its module's add_arguments adds its own options to the command's one parser, and its misplaced(args) refuses
    # them when the other implementation runs
    adds_arguments: bool


VARIANTS: dict[str, Variant] = {
    # Ray Data: the model in Ray actors; the Ray options join the labeler's in one parser
    "label": Variant("scalablemap.fleet.cli", "ray", lambda a: a.engine == "ray", adds_arguments=True),
    # a whole map (map frame), its options declared with the rest of render's
    "render": Variant("scalablemap.maps.render_cli", "geo", lambda a: a.map is not None, adds_arguments=False),
}


class CommandParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one sentence on stderr (exit 2): the problem, naming the option,
    the closest known option for a mistyped one, and where the help is. Sub-parsers inherit it."""

    argv: list[str] = []

    def parse_args(self, args=None, namespace=None):
        self.argv = list(sys.argv[1:] if args is None else args)  # for a hint when a required option is missing
        return super().parse_args(args, namespace)

    def error(self, message: str):
        hint = self._closest(message)
        self.exit(
            2,
            error_line(self.prog.removeprefix("scalablemap").strip(), f"{message}{hint} (see `{self.prog} --help`)")
            + "\n",
        )

    def _closest(self, message: str) -> str:
        """'; did you mean --samples?' for the first mistyped option, given or behind a missing required one."""
        known = sorted(set(re.findall(r"--[A-Za-z0-9][\w-]*", self.format_usage())))
        if message.startswith("unrecognized arguments:"):
            words, lead = message.split(":", 1)[1].split(), ""
        elif "required" in message:  # a mistyped required option is reported as missing
            words, lead = self.argv, "unrecognized "
        else:
            return ""
        for word in (w.split("=", 1)[0] for w in words if w.startswith("--")):
            if any(k.startswith(word) for k in known):  # known, or an abbreviation argparse accepts
                continue
            close = difflib.get_close_matches(word, known, n=1, cutoff=0.6)
            if close:
                return f"; {lead}{word}: did you mean {close[0]}?" if lead else f"; did you mean {close[0]}?"
        return ""


def _missing(name: str, exc: ModuleNotFoundError, extra: str | None) -> int:
    """Report a missing optional dependency with the extra that installs it (exit 2); re-raise anything else."""
    from scalablemap._extras import explain

    err = explain(exc, f"scalablemap {name}", prefer=extra)
    if err is None:
        raise exc
    return usage_error(name, err)


def _top_parser() -> argparse.ArgumentParser:
    p = CommandParser(
        prog="scalablemap",
        description="ScalableMap Serve. All coordinates: nuScenes ego frame (x forward, y left, z up, metres, "
        "origin at the rear axle on the ground).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n" + "\n".join(f"  {k:18s}{v[1]}" for k, v in COMMANDS.items()),
    )
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("command", nargs="?", help="one of the commands below")
    p.add_argument("arguments", nargs=argparse.REMAINDER, help="the command's options (`scalablemap COMMAND -h`)")
    return p


def command_parser(name: str):
    """(module, parser) of the subcommand `name`: one parser holding every option of the command, its second
    implementation's included (the docs' tests parse every documented command line with it).
    ModuleNotFoundError when an optional extra is missing."""
    module = importlib.import_module(COMMANDS[name][0])
    parser = CommandParser(prog=f"scalablemap {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)  # may read the model's config (the ablation rows, for `train`)
    variant = VARIANTS.get(name)
    if variant is not None and variant.adds_arguments:
        importlib.import_module(variant.module).add_arguments(parser)
    return module, parser


def implementation(name: str, args: argparse.Namespace) -> tuple[str, str | None]:
    """(module, extra) that runs the parsed `scalablemap NAME` (label --engine ray: the fleet; render --map: a
    whole map)."""
    module, _help, extra = COMMANDS[name]
    variant = VARIANTS.get(name)
    if variant is not None and variant.applies(args):
        return variant.module, variant.extra
    return module, extra


def main(argv: list[str] | None = None) -> int:
    top = _top_parser()
    ns = top.parse_args(sys.argv[1:] if argv is None else argv)
    if ns.version:
        from scalablemap import __version__

        print(__version__)
        return 0
    if ns.command is None:
        top.print_help()
        return 0
    name = ns.command
    if name not in COMMANDS:
        top.error(f"unknown command {name!r}; choose from {', '.join(COMMANDS)}")
    if name in ("serve", "train", "eval", "bench", "info"):  # torch commands: allocator tuning before torch runs
        from scalablemap._malloc import tune_malloc

        tune_malloc()
    try:
        module, parser = command_parser(name)
    except ModuleNotFoundError as e:  # an optional extra is missing (importing the module or building its options)
        return _missing(name, e, COMMANDS[name][2])
    args = parser.parse_args(ns.arguments)
    module_name, extra = implementation(name, args)
    variant = VARIANTS.get(name)
    if variant is not None and variant.adds_arguments and module_name != variant.module:
        problem = importlib.import_module(variant.module).misplaced(args)
        if problem:
            parser.error(problem)
    try:
        if module_name != module.__name__:
            module = importlib.import_module(module_name)
        rc = module.main(args)
    except ModuleNotFoundError as e:  # a lazily imported optional dependency (e.g. torch for eval --checkpoint)
        return _missing(name, e, extra)
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
