"""The ``flockenv`` console script (:mod:`experiments.cli`): every subcommand reaches its script's ``main``."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import cli


def test_every_command_names_a_module_with_main():
    for name, (module, text) in cli.COMMANDS.items():
        assert callable(importlib.import_module(module).main), name
        assert text


def test_help_lists_the_commands(capsys):
    cli.main(["--help"])
    out = capsys.readouterr().out
    assert all(name in out for name in cli.COMMANDS)


def test_unknown_command_exits_2_with_a_suggestion(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["comapre"])
    assert exc.value.code == 2
    assert "did you mean 'compare'" in capsys.readouterr().err


def test_a_command_gets_its_own_arguments_and_program_name(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["robustness", "--loss", "2"])  # the script's own check
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: flockenv robustness") and "--loss" in err


def test_the_wheel_installs_the_console_script():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    scripts = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"flockenv": "experiments.cli:main"}


def test_python_dash_m_runs_it():
    done = subprocess.run([sys.executable, "-m", "experiments.cli", "--help"], capture_output=True, text=True,
                          check=True)
    assert "compare" in done.stdout


def test_version_and_the_train_alias(capsys):
    cli.main(["--version"])
    assert capsys.readouterr().out.startswith("flockenv ")
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--help"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("usage: flockenv train-rl")
