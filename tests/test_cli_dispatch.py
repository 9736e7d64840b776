"""`scalablemap`'s dispatch: the top parser hands the command its arguments, the command builds one parser (a
second implementation's options included), and the implementation is chosen from the parsed arguments."""

from __future__ import annotations

import pytest

from scalablemap.cli import COMMANDS, VARIANTS, command_parser, implementation, main


def _parse(name, argv):
    _module, parser = command_parser(name)
    return parser.parse_args(argv)


def test_label_has_one_parser_and_the_engine_option_picks_the_implementation():
    base = ["--manifest", "m.jsonl", "--out", "o"]
    http = _parse("label", [*base, "--server", "http://a"])
    assert implementation("label", http) == (COMMANDS["label"][0], None)
    ray = _parse("label", [*base, "--engine", "ray", "--num-actors", "2", "--manifest", "s3://b/m.jsonl"])
    assert implementation("label", ray) == ("scalablemap.fleet.cli", "ray")
    assert ray.num_actors == 2 and ray.manifest == "s3://b/m.jsonl"  # a URI stays a string


def test_render_map_is_chosen_from_the_parsed_option_in_any_spelling(tmp_path):
    for argv in (["--map", "m.geojson"], ["--map=m.geojson"], ["--ma", "m.geojson"]):  # argparse's abbreviation too
        args = _parse("render", [*argv, "--out", "o.png"])
        assert implementation("render", args) == ("scalablemap.maps.render_cli", "geo"), argv
    args = _parse("render", ["--prediction", "p.geojson", "--out", "o.png"])
    assert implementation("render", args)[0] == COMMANDS["render"][0]


def test_an_option_of_the_other_engine_is_refused(capsys, tmp_path):
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as e:  # a usage error, as argparse's own
        main(["label", "--manifest", "m.jsonl", "--server", "http://a", "--out", str(out), "--num-actors", "2"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.startswith("scalablemap label: error: --num-actors is an option of --engine ray"), err
    assert not out.exists()


def test_label_without_a_server_needs_one_or_the_ray_engine(capsys, tmp_path):
    (tmp_path / "m.jsonl").write_text("")
    assert main(["label", "--manifest", str(tmp_path / "m.jsonl"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--server URL is needed with --engine http" in err and err.startswith("scalablemap label: error: ")


def test_unknown_command_and_top_level_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["lable"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("scalablemap: error: unknown command 'lable'"), err
    assert main([]) == 0 and "commands:" in capsys.readouterr().out
    assert main(["--version"]) == 0


def test_every_variant_names_a_command():
    assert set(VARIANTS) <= set(COMMANDS)
