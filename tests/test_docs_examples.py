"""Every code block of the README and of the getting-started page, run or checked.

* ``python`` blocks run as they are, each in a fresh interpreter (``cwd`` a temporary folder, so nothing is
  written into the repository; ``MPLBACKEND=Agg``); a block that the two pages share runs once. Where a
  ``text`` block follows one, it is the output the block prints: the same words, the numbers to their last digit.
  No warning may come from the block or from the project's code.
* ``bash`` blocks and the commands in inline code (`` `python -m ...` ``, `` `flockenv ...` ``,
  `` `pip install ...` ``) are not run (the README's own commands install the package and run the whole suite,
  this test included): each command is checked instead. ``python -m experiments.X`` and ``flockenv COMMAND``
  parse their arguments with the command's own parser (stopped right after it, nothing runs: options,
  choices and subcommands exist); other modules must import (``python -m pytest``); ``pip install`` extras
  must exist in ``pyproject.toml``; ``sphinx-build``'s source folder must hold a ``conf.py``; the README's test
  command is the one ``.ci/run`` runs, and the RL clients' install lines on their pages are ``.ci/run``'s.
* A block that needs an optional heavy install may be marked, on the line before its fence,
  ``<!-- no-test: reason -->``: it is reported as skipped with that reason (``pytest -ra``). None is now.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import io
import math
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/getting_started.md")
RL_CLIENT_PAGES = {"torchrl": "docs/rl/torchrl.md", "rllib": "docs/rl/rllib.md", "benchmarl": "docs/rl/benchmarl.md"}
FENCE = re.compile(r"^```(\S*)\s*$")
NO_TEST = re.compile(r"^<!--\s*no-test:\s*(.+?)\s*-->$")
INLINE_COMMAND = re.compile(r"`((?:python -m|flockenv|pip install) [^`]+)`")
NUMBER = re.compile(r"^[-+]?\d+(\.\d+)?$")


@dataclass(frozen=True)
class Block:
    where: str  # "README.md:20": the file and the line of the opening fence
    lang: str
    code: str
    no_test: str | None = None  # the reason of a <!-- no-test: reason --> marker right before the fence
    output: str | None = None  # a ```text block right after it: what it prints


def fenced_blocks(text: str, name: str) -> list[Block]:
    """The fenced code blocks of a Markdown text, in order (top-level ``` fences)."""
    lines, blocks, i = text.splitlines(), [], 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match or not match.group(1):
            i += 1
            continue
        start, body = i, []
        i += 1
        while i < len(lines) and lines[i].rstrip() != "```":
            body.append(lines[i])
            i += 1
        before = next((line.strip() for line in reversed(lines[:start]) if line.strip()), "")
        marker = NO_TEST.match(before)
        blocks.append(Block(f"{name}:{start + 1}", match.group(1), "\n".join(body) + "\n",
                            marker.group(1) if marker else None))
        i += 1
    # a ```text block separated from the block before it by blank lines only is that block's output
    out = []
    for block in blocks:
        if block.lang == "text" and out and out[-1].output is None and _adjacent(lines, out[-1], block):
            out[-1] = Block(out[-1].where, out[-1].lang, out[-1].code, out[-1].no_test, block.code)
        else:
            out.append(block)
    return out


def _adjacent(lines: list[str], first: Block, second: Block) -> bool:
    end = int(first.where.rsplit(":", 1)[1]) + first.code.count("\n")  # the line of first's closing fence
    start = int(second.where.rsplit(":", 1)[1]) - 1
    return all(not line.strip() for line in lines[end + 1:start])


def doc_blocks(names=DOCS) -> list[Block]:
    return [b for name in names for b in fenced_blocks((REPO / name).read_text(encoding="utf-8"), name)]


def unique_python_blocks() -> list[tuple[Block, list[str]]]:
    """Each distinct python block once (the README and the getting-started page share some): the one of them
    that shows its output if one does, and where else it is."""
    groups: dict[str, list[Block]] = {}
    for block in doc_blocks():
        if block.lang == "python":
            groups.setdefault(block.code, []).append(block)
    out = []
    for same in groups.values():
        shown = next((b for b in same if b.output is not None), same[0])
        out.append((shown, [b.where for b in same if b is not shown]))
    return out


# --- python blocks: run -------------------------------------------------------------------------------------

def run_python_block(block: Block, tmp_path: Path, timeout: float = 300) -> str:
    """Run ``block`` in a fresh interpreter in ``tmp_path``; fail (with its output) unless it exits 0, prints
    its ``output`` and warns nothing from the block or the project. Returns what it printed."""
    script = tmp_path / "block.py"
    script.write_text(block.code, encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    try:
        run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{block.where}: still running after {timeout} s")
    if run.returncode != 0:
        pytest.fail(f"{block.where} exited with {run.returncode}:\n{block.code}\n--- stdout\n{run.stdout}"
                    f"\n--- stderr\n{run.stderr[-4000:]}")
    ours = re.compile(rf"({re.escape(str(script))}|{re.escape(str(REPO))}/(flockenv|policies|experiments)/)"
                      r"\S*:\d+: \w*Warning")
    warned = [line for line in run.stderr.splitlines() if ours.search(line)]
    if warned:
        pytest.fail(f"{block.where} warned:\n" + "\n".join(warned))
    if block.output is not None:
        check_output(block.where, run.stdout, block.output)
    return run.stdout


def check_output(where: str, printed: str, expected: str) -> None:
    """``printed`` has ``expected``'s lines: the same words, numbers within 0.2 % or 0.011 (one in the last of two
    decimals: another CPU may round 4.9545 the other way)."""
    got = [line.split() for line in printed.strip().splitlines()]
    want = [line.split() for line in expected.strip().splitlines()]
    ok = len(got) == len(want) and all(len(g) == len(w) and all(_same(a, b) for a, b in zip(g, w, strict=True))
                                       for g, w in zip(got, want, strict=True))
    if not ok:
        pytest.fail(f"{where} printed\n{printed}\nbut its page shows\n{expected}")


def _same(got: str, want: str) -> bool:
    if NUMBER.match(got) and NUMBER.match(want):
        return math.isclose(float(got), float(want), rel_tol=0.002, abs_tol=0.011)
    return got == want


@pytest.mark.parametrize("block, also", unique_python_blocks(),
                         ids=[b.where for b, _ in unique_python_blocks()])
def test_python_block_runs(block, also, tmp_path):
    if block.no_test:
        pytest.skip(f"{block.where} (no-test): {block.no_test}")
    run_python_block(block, tmp_path)


# --- shell blocks and inline commands: checked ----------------------------------------------------------

class _Parsed(Exception):
    """Raised by the patched ``ArgumentParser.parse_args``: the command's arguments parsed, stop before it runs."""


def commands(shell: str) -> list[list[str]]:
    """The simple commands of a shell text: lines (with ``\\`` continuations), split at ``&&``, ``||``, ``;``
    and ``|``, without the parentheses of a subshell."""
    shell = re.sub(r"\\\n", " ", shell)
    out = []
    for line in shell.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        for part in re.split(r"&&|\|\||;|\|", line):
            words = shlex.split(part.strip().strip("()"))
            if words:
                out.append(words)
    return out


def extras() -> set[str]:
    """The extras of ``pyproject.toml`` (``[project.optional-dependencies]``)."""
    text = (REPO / "pyproject.toml").read_text()
    try:
        import tomllib  # Python 3.11+
    except ModuleNotFoundError:
        section = text.split("[project.optional-dependencies]", 1)[1].split("\n[", 1)[0]
        return set(re.findall(r"^([A-Za-z0-9][\w.-]*)\s*=", section, re.M))
    return set(tomllib.loads(text)["project"]["optional-dependencies"])


def parse_only(run, argv: list[str], complete: bool = True) -> None:
    """Call ``run(argv)`` (a command's ``main``) with ``ArgumentParser.parse_args`` stopping it right after the
    parse; fail with argparse's message where the arguments do not parse. Not ``complete`` (a command named in
    the prose, `` `flockenv train` ``): its required arguments may be missing, nothing else."""
    original = argparse.ArgumentParser.parse_args

    def parse_args(self, args=None, namespace=None):
        original(self, args, namespace)
        raise _Parsed

    argparse.ArgumentParser.parse_args = parse_args
    stderr, stdout = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(stdout):
            run(argv)
    except _Parsed:
        return
    except SystemExit as stop:
        message = stderr.getvalue().strip()
        if stop.code not in (0, None) and (complete or "the following arguments are required" not in message):
            pytest.fail(f"{argv}: {message or stop}")  # (--help exits 0)
        return
    finally:
        argparse.ArgumentParser.parse_args = original
    if "--help" not in argv and "--version" not in argv:
        pytest.fail(f"{argv}: the command returned without parsing arguments with argparse")


def check_command(words: list[str], where: str) -> None:
    """Fail unless ``words`` (one simple command) names what exists; see the module docstring. Inline commands
    (``where`` ends with "(inline)") may leave out required arguments."""
    complete = not where.endswith("(inline)")
    program, args = words[0], words[1:]
    if program in ("python", "python3") and args[:1] == ["-m"] and len(args) > 1:
        module, rest = args[1], args[2:]
        if module.rsplit(".", 1)[-1].isupper():  # a placeholder: python -m experiments.X
            return
        if module.startswith("experiments."):
            parse_only(importlib.import_module(module).main, rest, complete)
        elif importlib.util.find_spec(module) is None:
            pytest.fail(f"{where}: no module {module!r} ({' '.join(words)})")
    elif program == "flockenv":
        if args[:1] and args[0].isupper():  # a placeholder: flockenv COMMAND
            return
        from experiments import cli

        if args and not args[0].startswith("-") and cli.ALIASES.get(args[0], args[0]) not in cli.COMMANDS:
            pytest.fail(f"{where}: flockenv has no command {args[0]!r} (it has {sorted(cli.COMMANDS)})")
        parse_only(cli.main, args, complete)
    elif program == "pip" and args[:1] == ["install"]:
        for arg in args[1:]:
            if arg.startswith("."):
                match = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", arg)
                assert match and (REPO / "pyproject.toml").is_file(), f"{where}: {arg!r} in {' '.join(words)}"
                unknown = set(filter(None, (match.group(1) or "").split(","))) - extras()
                assert not unknown, f"{where}: no extra {sorted(unknown)} in pyproject.toml ({' '.join(words)})"
    elif program == "sphinx-build":
        positional = [a for i, a in enumerate(args) if not a.startswith("-") and
                      not (i and args[i - 1] in ("-b", "-c", "-d", "-D", "-j", "-t", "-w"))]
        assert positional and (REPO / positional[0] / "conf.py").is_file(), \
            f"{where}: sphinx-build's source folder {positional[:1]} has no conf.py"
    else:
        pytest.fail(f"{where}: no check for {program!r} ({' '.join(words)}): add one to tests/test_docs_examples.py")


def shell_cases() -> list[tuple[str, list[str]]]:
    cases = [(b.where, words) for b in doc_blocks() if b.lang in ("bash", "sh", "shell", "console")
             for words in commands(b.code)]
    for name in DOCS:
        for number, line in enumerate((REPO / name).read_text(encoding="utf-8").splitlines(), 1):
            cases += [(f"{name}:{number} (inline)", words) for span in INLINE_COMMAND.findall(line)
                      for words in commands(span)]
    return cases


@pytest.mark.parametrize("where, words", shell_cases(), ids=[f"{w}:{' '.join(c)[:60]}" for w, c in shell_cases()])
def test_shell_command_names_what_exists(where, words):
    check_command(words, where)


def test_every_block_of_the_pages_is_run_or_checked():
    langs = {b.lang for b in doc_blocks()}
    assert langs <= {"python", "bash", "text"}, f"blocks this test neither runs nor checks: {langs}"
    assert sum(b.lang == "python" for b in doc_blocks()) >= 5 and len(unique_python_blocks()) >= 3
    assert len(shell_cases()) >= 15


def test_the_readme_commands_are_the_getting_started_ones_and_ci_runs_the_test_command():
    readme = [b.code for b in doc_blocks(["README.md"]) if b.lang == "bash"][:2]
    started = [b.code for b in doc_blocks(["docs/getting_started.md"]) if b.lang == "bash"][:2]
    assert readme == started  # "The two commands of the README"
    ci = (REPO / ".ci" / "run").read_text()
    assert f"({readme[1].strip()})" in ci  # .ci/run: "run the README's test command", as the README has it


def pip_installs(shell: str) -> list[str]:
    """Its ``pip install`` commands, without ``--quiet``."""
    return [" ".join(w for w in words if w != "--quiet") for words in commands(shell)
            if words[:2] == ["pip", "install"]]


@pytest.mark.parametrize("client", sorted(RL_CLIENT_PAGES))
def test_rl_client_install_lines_are_those_of_ci(client):
    page = (REPO / RL_CLIENT_PAGES[client]).read_text(encoding="utf-8")
    shown = [line for b in fenced_blocks(page, client) if b.lang == "bash" for line in pip_installs(b.code)]
    section = re.search(rf"^fresh_venv \.ci-venv-{client}\n(.*?)^deactivate", (REPO / ".ci" / "run").read_text(),
                        re.S | re.M)
    assert section, f".ci/run has no venv for {client}"
    assert shown == pip_installs(section.group(1)), f"{RL_CLIENT_PAGES[client]} installs {shown}"


# --- the checks can fail --------------------------------------------------------------------------------

def test_a_broken_block_fails(tmp_path):
    with pytest.raises(pytest.fail.Exception, match="exited with 1"):
        run_python_block(Block("x.md:1", "python", "import math\nmath.no_such_function()\n"), tmp_path)
    with pytest.raises(pytest.fail.Exception, match="but its page shows"):
        run_python_block(Block("x.md:1", "python", "print('d_a 6.61')\n", output="d_a 6.55\n"), tmp_path)
    run_python_block(Block("x.md:1", "python", "print('d_a 6.551')\n", output="d_a 6.55\n"), tmp_path)
    with pytest.raises(pytest.fail.Exception, match="warned"):
        run_python_block(Block("x.md:1", "python", "import warnings\nwarnings.warn('stale')\n"), tmp_path)


@pytest.mark.parametrize("command, message", [
    ("python -m experiments.no_such_script", "No module named"),
    ("python -m no_such_module", "no module"),
    ("flockenv no-such-command", "no command"),
    ("python -m experiments.compare --no-such-option", "unrecognized arguments"),
    ("flockenv compare --solver bogus", "invalid choice"),
    ('pip install -e ".[no-such-extra]"', "no extra"),
    ("sphinx-build -b html nowhere out", "no conf.py"),
    ("make docs", "no check for"),
])
def test_a_command_that_names_what_does_not_exist_fails(command, message):
    with pytest.raises((pytest.fail.Exception, AssertionError, ModuleNotFoundError), match=message):
        for words in commands(command):
            check_command(words, "x.md:1")


def test_markers_and_outputs_are_read():
    text = ("intro\n\n<!-- no-test: needs torchrl -->\n```python\nimport torchrl\n```\n\n```python\nprint(1)\n```\n"
            "\n```text\n1\n```\n\n```bash\necho hi\n```\n")
    marked, printing, shell = fenced_blocks(text, "x.md")
    assert (marked.where, marked.no_test, marked.output) == ("x.md:4", "needs torchrl", None)
    assert (printing.code, printing.no_test, printing.output) == ("print(1)\n", None, "1\n")
    assert shell.lang == "bash" and commands(shell.code) == [["echo", "hi"]]
