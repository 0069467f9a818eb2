"""Issue 14: every code block of README.md and docs/*.md is exercised, so the docs show the
code and the commands as they are.

- ``python``: run (in a scratch directory); a line ``<expr>  # torch.Size([...])`` (or
  ``# [...]``) has that shape; what a block prints is the ``text`` block right after it. A block
  of definitions only (``def``/``class``) is an excerpt: it is found verbatim in the package or
  in ``docs/examples/``.
- ``bash``: every command is checked without training to the end: ``train.py`` and
  ``scripts/analyze.py`` overrides compose into a valid config (each job of a ``-m`` sweep;
  seeds other than the first are left out, they change no key), a script's options are accepted
  by its own parser, ``pip install`` names extras that exist, a Hydra launcher is installed or
  its extra names its plugin, a test path exists.
- ``yaml``: a block that names a file of the repository (``# conf/...yaml``) holds what the file
  holds; one that names a file for the user to write (``... then: python train.py ...``)
  composes with that command when written there.
- ``json``: ``docs/evaluation.md``'s is checked against a real ``evaluation.json`` in
  ``tests/test_evaluate.py``.
- ``text``: math, trees and printed output; not code.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import io
import itertools
import re
import shlex
import shutil
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from helpers import ROOT, load_script

DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
LANGUAGES = {"python", "bash", "yaml", "json", "text"}
FENCE = re.compile(r"^```(\w*)\n(.*?)^```[ \t]*$", re.S | re.M)


@dataclass(frozen=True)
class Block:
    page: Path
    line: int
    language: str
    code: str
    end: int  # offset of the closing fence in the page's text

    def __str__(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks(language: str | None = None) -> list[Block]:
    found = []
    for page in PAGES:
        text = page.read_text()
        for match in FENCE.finditer(text):
            line = text.count("\n", 0, match.start()) + 1
            block = Block(page, line, match.group(1), match.group(2), match.end())
            if language is None or block.language == language:
                found.append(block)
    return found


def ids(items) -> list[str]:
    return [str(item) for item in items]


def test_every_code_block_says_its_language():
    unnamed = [f"{b} ```{b.language}" for b in blocks() if b.language not in LANGUAGES]
    assert not unnamed, f"blocks must be one of {sorted(LANGUAGES)}: {unnamed}"


# ---------------------------------------------------------------------------------- python
def _is_excerpt(code: str) -> bool:
    """Definitions shown out of their module: no imports, and a ``def`` or ``class`` first."""
    tree = ast.parse(code)
    imports = any(isinstance(n, ast.Import | ast.ImportFrom) for n in ast.walk(tree))
    return not imports and isinstance(tree.body[0], ast.FunctionDef | ast.ClassDef)


def _sources() -> dict[Path, str]:
    files = [*(ROOT / "dcm_torchrl").rglob("*.py"), *(DOCS / "examples").rglob("*.py")]
    return {path: path.read_text() for path in files}


def _shape_checks(code: str) -> list[tuple[int, str, str]]:
    """``(line, expression, shape)`` of the lines ``<expr>  # torch.Size([..])`` / ``# [..]``."""
    checks = []
    for number, line in enumerate(code.splitlines(), 1):
        match = re.fullmatch(r"(\S.*?)\s+#\s*(torch\.Size\(\[[\d, ]*\]\)|\[[\d, ]*\])", line)
        if match:
            checks.append((number, match.group(1), match.group(2)))
    return checks


def _output_after(block: Block) -> str | None:
    """The ``text`` block right after ``block`` (at most three lines of prose between)."""
    text = block.page.read_text()
    following = FENCE.search(text, block.end)
    if following is None or following.group(1) != "text":
        return None
    between = text[block.end : following.start()].strip()
    return following.group(2) if between.count("\n") < 3 else None


@pytest.mark.parametrize("block", blocks("python"), ids=ids(blocks("python")))
def test_the_python_block_runs(block, tmp_path, monkeypatch):
    import torch

    code = textwrap.dedent(block.code)
    if _is_excerpt(code):
        shown = [textwrap.indent(code, " " * k, lambda line: True) for k in (0, 4, 8)]
        assert any(s in source for s in shown for source in _sources().values()), (
            f"{block}: a block of definitions must be the code of the package or of "
            "docs/examples/, verbatim"
        )
        return
    monkeypatch.chdir(tmp_path)  # a block that trains writes its run here
    namespace: dict = {"__name__": "__docs__"}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, str(block), "exec"), namespace)  # noqa: S102 (the docs' own code)
    for line, expression, shape in _shape_checks(code):
        value = eval(expression, namespace)  # noqa: S307
        expected = eval(shape, {"torch": torch})  # noqa: S307
        assert list(value) == list(expected), f"{block}, line {line}: {expression} is {value}"
    output = _output_after(block)
    if printed.getvalue():
        assert output is not None, f"{block} prints; its output belongs in a text block after it"
        assert printed.getvalue() == output, f"{block}: prints\n{printed.getvalue()}"


# ------------------------------------------------------------------------------------ bash
def _commands(block: Block) -> list[list[str]]:
    """The block's commands as argument lists: continuations joined, comments dropped, ``&&``
    and ``|`` split, ``X=...`` assignments and ``for v in ...; do ...; done`` expanded,
    ``$PWD`` the repository, a placeholder ``<name>`` the word ``name``, ``[--flag]`` both
    without and with the flag."""
    variables = {"PWD": str(ROOT)}
    commands = []
    for line in block.code.replace("\\\n", " ").splitlines():
        loop = re.fullmatch(r"\s*for (\w+) in ([^;]*); do (.*); done\s*", line)
        bodies = [line]
        if loop:
            name, values, body = loop.groups()
            bodies = [body.replace(f"${name}", value) for value in values.split()]
        for body in bodies:
            for part in re.split(r"&&|\|", body):
                words = shlex.split(part, comments=True)
                if words and all(re.fullmatch(r"[A-Z_]+=.*", w) for w in words):
                    variables.update(w.split("=", 1) for w in words)
                    continue
                words = [re.sub(r"\$(\w+)", lambda m: variables[m.group(1)], w) for w in words]
                words = [re.sub(r"<(\w+)>", r"\1", w) for w in words]  # <date>: a placeholder
                if words:
                    commands.extend(_optional_flags(words))
    return commands


def _optional_flags(words: list[str]) -> list[list[str]]:
    optional = [w for w in words if re.fullmatch(r"\[--[\w-]+\]", w)]
    plain = [w for w in words if w not in optional]
    return [plain, *([*plain, flag[1:-1]] for flag in optional)]


def _extras() -> dict[str, list[str]]:
    """The installed package's extras and their requirements (its metadata, from pyproject)."""
    from importlib.metadata import metadata

    meta = metadata("dcm_torchrl")
    extras: dict[str, list[str]] = {name: [] for name in meta.get_all("Provides-Extra") or []}
    for requirement in meta.get_all("Requires-Dist") or []:
        marker = re.search(r"""extra\s*==\s*["']([\w-]+)["']""", requirement)
        if marker:
            extras[marker.group(1)].append(requirement.split(";")[0].strip())
    return extras


EXTRAS = _extras()
#: ``hydra/launcher=<name>``: the plugin that provides it (module, distribution).
LAUNCHERS = {
    "joblib": ("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher"),
    "submitit_slurm": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher"),
    "ray": ("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher"),
}


def _launcher_or_skip(overrides: list[str]) -> list[str]:
    """The overrides to compose: a launcher that is not installed here is checked against the
    extras (one of them must install its plugin) and left out with its ``hydra.launcher.*``."""
    import importlib.util

    launcher = next(
        (o.split("=", 1)[1] for o in overrides if o.startswith("hydra/launcher=")), None
    )
    if launcher is None:
        return overrides
    assert launcher in LAUNCHERS, f"hydra/launcher={launcher}: not a launcher the docs know"
    module, distribution = LAUNCHERS[launcher]
    if importlib.util.find_spec(module) is not None:
        return overrides
    assert any(dep.startswith(distribution) for deps in EXTRAS.values() for dep in deps), (
        f"hydra/launcher={launcher}: no extra installs {distribution}"
    )
    return [o for o in overrides if not o.startswith(("hydra/launcher=", "hydra.launcher."))]


def _jobs(args: list[str]) -> list[list[str]]:
    """The jobs of ``python train.py <args>``: one, or each job of a ``-m`` sweep (Hydra's own
    override parser), with only the first of several seeds."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if "-m" not in args and "--multirun" not in args:
        return [args]
    overrides = [a for a in args if a not in ("-m", "--multirun")]
    choices = []
    for override in OverridesParser.create().parse_overrides(overrides):
        key = override.get_key_element()
        if override.is_sweep_override():
            values = list(override.sweep_string_iterator())
            choices.append([f"{key}={v}" for v in (values[:1] if key == "seed" else values)])
        else:
            choices.append([override.input_line])
    return [list(job) for job in itertools.product(*choices)]


def _compose(args: list[str], config_name: str = "config") -> None:
    from dcm_torchrl.compose import compose_config

    for job in _jobs(args):
        compose_config(_launcher_or_skip(job), config_name=config_name)


class _Parsed(Exception):
    pass


def _parses(script: str, args: list[str]) -> None:
    """``scripts/<script>.py <args>`` gets past its own argument parser (and stops there)."""
    module = load_script(script)
    if hasattr(module, "parse_args"):
        module.parse_args(args)
        return
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, argv=None, namespace=None):
        original(self, argv, namespace)
        raise _Parsed

    with pytest.MonkeyPatch.context() as patch, pytest.raises(_Parsed):
        patch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
        module.main(args)


#: pytest options the docs use that take a value (pytest-xdist's workers and distribution).
PYTEST_VALUED_OPTIONS = ("-n", "--dist", "-k", "-p")


def _check(words: list[str], monkeypatch, capsys) -> None:
    program, *args = words
    if program == "pip":
        assert args[0] == "install"
        for word in args[1:]:
            if word.startswith("torch=="):
                assert f'"{word}"' in (ROOT / ".ci/run").read_text(), f"{word}: not CI's torch"
            for extras in re.findall(r"\[([\w,-]+)\]", word):
                for extra in extras.split(","):
                    assert extra in EXTRAS, f"pip install {word}: no extra {extra!r}"
        return
    if program in ("tensorboard", "mkdir", "cp", "grep"):
        return  # a viewer and shell utilities
    if program == "dcm-train":
        program, args = "python", ["train.py", *args]
    assert program == "python", f"{' '.join(words)}: a command the docs test does not know"
    target, *rest = args
    if target == "-m":
        module, *paths = rest
        assert module == "pytest"
        valued = iter(paths)
        for word in valued:
            if word in PYTEST_VALUED_OPTIONS:
                next(valued)  # the option's value (-n auto), not a path
            elif not word.startswith("-"):
                assert (ROOT / word.split("::")[0]).exists(), word
    elif target == "train.py" and rest == ["--help"]:
        from helpers import train_py_in_process

        with pytest.raises(SystemExit):  # Hydra's help ends the process
            train_py_in_process(monkeypatch)("--help")
        assert "docs/configuration.md" in capsys.readouterr().out
    elif target == "train.py":
        _compose(rest)
    elif target == "scripts/analyze.py":
        _compose(rest, config_name="analyze")
    elif target == "scripts/evaluate.py":
        from dcm_torchrl.evaluate import parse_args

        parse_args(rest)
    elif target.startswith("scripts/"):
        _parses(Path(target).stem, rest)
    elif target.startswith("docs/examples/"):  # run, as shown, for a few steps
        _run_example(target, rest)
    else:
        raise AssertionError(f"{' '.join(words)}: a command the docs test does not know")


#: What a docs/examples script's command gets added, to train for a few steps (in tmp).
EXAMPLE_RUN = ["total_steps=200", "num_envs=2", "eval_interval=0", "progress=false"]


def _run_example(script: str, args: list[str]) -> None:
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as scratch:
        run = [*args, *EXAMPLE_RUN, f"hydra.run.dir={scratch}/run"]
        done = subprocess.run(
            [sys.executable, str(ROOT / script), *run], capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-3000:]
        assert (Path(scratch) / "run" / "summary.json").exists(), done.stdout[-2000:]


@pytest.mark.parametrize("block", blocks("bash"), ids=ids(blocks("bash")))
def test_the_bash_block_is_valid(block, monkeypatch, capsys):
    commands = _commands(block)
    assert commands, f"{block}: an empty block"
    for words in commands:
        try:
            _check(words, monkeypatch, capsys)
        except Exception as error:
            raise AssertionError(f"{block}: {' '.join(words)}\n{error}") from error


# ------------------------------------------------------------------------------------ yaml
def _is_part_of(shown, actual) -> bool:
    if isinstance(shown, dict):
        return isinstance(actual, dict) and all(
            k in actual and _is_part_of(v, actual[k]) for k, v in shown.items()
        )
    return shown == actual


@pytest.mark.parametrize("block", blocks("yaml"), ids=ids(blocks("yaml")))
def test_the_yaml_block_is_the_file_it_names(block, tmp_path, monkeypatch):
    first = block.code.splitlines()[0]
    named = re.search(r"#\s*(conf/\S+\.yaml)", first)
    assert named, f"{block}: the first line names the file (# conf/<group>/<name>.yaml)"
    path, shown = named.group(1), yaml.safe_load(block.code)
    if (ROOT / path).exists():
        actual = yaml.safe_load((ROOT / path).read_text())
        assert _is_part_of(shown, actual), f"{block}: {path} holds\n{actual}"
        return
    then = re.search(r"then:\s*(python train\.py .*)$", first)
    assert then, f"{block}: {path} does not exist and no command says how it is used"
    import dcm_torchrl.compose

    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "conf", conf)
    (conf / path.removeprefix("conf/")).write_text(block.code)
    monkeypatch.setattr(dcm_torchrl.compose, "CONFIG_DIR", str(conf))
    _compose(shlex.split(then.group(1))[2:])
