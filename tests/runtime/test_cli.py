"""CLI conveniences through runtime.cli.main: --version, global options after the subcommand,
and `--set section.key=value` on every command that takes a configuration."""
import logging
import tomllib
from pathlib import Path

import pytest

from runtime import cli, config

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def root_level():
    root = logging.getLogger()
    saved = root.level
    yield root
    root.setLevel(saved)


def test_version_prints_the_package_version_and_exits_0(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"rockstep {version}"


@pytest.mark.parametrize("argv, level", [
    (["config", "show"], logging.INFO),
    (["--log-level", "WARNING", "config", "show"], logging.WARNING),
    (["config", "show", "--log-level", "ERROR"], logging.ERROR),
    (["config", "--log-level", "DEBUG", "show"], logging.DEBUG),
    (["--log-level", "ERROR", "config", "show", "--log-level", "DEBUG"], logging.DEBUG),
])
def test_log_level_is_accepted_before_and_after_the_subcommand(argv, level, root_level, capsys):
    assert cli.main(argv) == 0
    assert root_level.level == level
    assert "[loop]" in capsys.readouterr().out


def test_every_subcommand_takes_the_global_options_and_every_config_command_takes_set():
    parser = cli.build_parser()
    parsers = list(cli._subcommand_parsers(parser))
    with_config = [p for p in parsers if "--config" in p._option_string_actions]
    assert len(parsers) > 20 and len(with_config) >= 10
    for p in parsers:
        assert "--log-level" in p._option_string_actions, p.prog
    for p in with_config:
        assert "--set" in p._option_string_actions, p.prog
    args = parser.parse_args(["bench", "protocol", "--log-level", "DEBUG", "--only", "codec"])
    assert args.log_level == "DEBUG" and args.only == "codec"
    with pytest.raises(SystemExit) as e:
        parser.parse_args(["config", "show", "--log-level", "LOUD"])
    assert e.value.code == 2


def test_set_overrides_the_file_then_the_defaults_and_does_not_outlive_the_command(tmp_path,
                                                                                   capsys):
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nrate_hz = 500.0\n[control]\nstand_s = 2.0\n")
    assert cli.main(["config", "show", str(f), "--set", "loop.rate_hz=250",
                     "--set", "driver.port=/dev/ttyUSB9", "--set", "sim.gui = true"]) == 0
    shown = tomllib.loads(capsys.readouterr().out)
    assert shown["loop"]["rate_hz"] == 250.0          # --set beats the file
    assert shown["control"]["stand_s"] == 2.0         # the file beats the defaults
    assert shown["driver"]["port"] == "/dev/ttyUSB9"  # a bare word is a string
    assert shown["sim"]["gui"] is True
    assert config.load(f).loop.rate_hz == 500.0       # nothing left behind after main
    assert config.load().loop.rate_hz == config.LoopConfig().rate_hz


@pytest.mark.parametrize("item, names", [
    ("loop.rate_hz=abc", "[loop] rate_hz: expected a number"),
    ("control.stand_s=-1", "[control] stand_s: -1.0 is out of range"),
    ("gait.bogus=1", "[gait] bogus: unknown key"),
    ("nosuch.key=1", "[nosuch]: unknown section"),
    ("loop.rate_hz", "--set 'loop.rate_hz': expected section.key=value"),
    ("rate_hz=250", "--set 'rate_hz=250': expected section.key=value"),
])
def test_bad_set_is_one_line_exit_2_naming_the_key(item, names, tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("")
    for argv in (["config", "show", "--set", item],
                 ["config", "check", str(f), "--set", item],
                 ["map", "--config", str(f), "--set", item],
                 ["run", "--sim", "--config", str(f), "--set", item]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith("rockstep: configuration error: "), err
        assert names in err, err


def test_file_and_sets_are_validated_together_and_errors_say_where(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nrate_hz = 300.0\n")            # 1000 Hz physics is not a multiple
    assert cli.main(["config", "check", str(f)]) == 2
    assert capsys.readouterr().err.startswith(f"rockstep: configuration error: {f}: [sim]")
    assert cli.main(["config", "check", str(f), "--set", "sim.physics_hz=900"]) == 0
    assert cli.main(["config", "check", str(f), "--set", "sim.physics_hz=950"]) == 2
    err = capsys.readouterr().err
    assert f"{f} with --set: [sim] physics_hz" in err and err.count("\n") == 1


def test_serve_check_applies_set(tmp_path, capsys):
    f = tmp_path / "serve.toml"
    f.write_text("[driver]\nkind = 'sim'\n")
    code = cli.main(["serve", "--config", str(f), "--check", "--set", "loop.rate_hz=-5"])
    assert code == 2
    assert "[loop] rate_hz" in capsys.readouterr().err
