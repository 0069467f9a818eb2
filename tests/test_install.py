"""A normal install (``pip install .``, a wheel) ships the configs: the repository's ``conf/`` is
installed as ``dcm_torchrl/conf`` (pyproject.toml's ``[tool.setuptools]``), and ``CONFIG_DIR`` is
that directory where it exists, else the checkout's ``conf/`` (issue 14).

What is checked here without building: the directory resolution of both layouts, that the
package list is complete and that every YAML file of ``conf/`` is declared package data, and that
a user's own config directory adds to the packaged one (``--config-dir``). The wheel's file list
is checked when it builds in a few seconds; ``.ci/run`` builds it, installs it in a fresh venv
and trains from another directory.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import dcm_torchrl
from dcm_torchrl.compose import CONFIG_DIR, config_dir

try:
    import tomllib  # Python 3.11
except ImportError:  # Python 3.10: tomli, where it is installed
    tomllib = None

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
#: The wheel test runs when the build takes at most this many seconds (about 2 here).
WHEEL_BUILD_LIMIT_S = 10


def setuptools_config() -> dict:
    """pyproject.toml's ``[tool.setuptools]`` (the ``[tool.setuptools.*]`` tables in it)."""
    toml = tomllib or pytest.importorskip("tomli")
    return toml.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def conf_yamls() -> set[str]:
    return {p.relative_to(CONF).as_posix() for p in CONF.rglob("*.yaml")}


def source_dir(package: str) -> Path:
    """Where setuptools takes ``package`` from: its ``package-dir`` mapping (or its nearest
    mapped parent's), else the dotted path from the repository root."""
    mapping = setuptools_config().get("package-dir", {})
    parts = package.split(".")
    for k in range(len(parts), 0, -1):
        parent = ".".join(parts[:k])
        if parent in mapping:
            return ROOT / mapping[parent] / Path(*parts[k:])
    return ROOT / Path(*parts)


def test_config_dir_of_both_layouts(tmp_path):
    package = tmp_path / "site-packages" / "dcm_torchrl"
    package.mkdir(parents=True)
    assert config_dir(package) == tmp_path / "site-packages" / "conf"  # a checkout: ../conf
    (package / "conf").mkdir()
    assert config_dir(package) == package / "conf"  # a wheel: the installed copy


def test_config_dir_here():
    here = Path(dcm_torchrl.__file__).resolve().parent
    assert Path(CONFIG_DIR) == config_dir(here)
    assert (Path(CONFIG_DIR) / "config.yaml").is_file()
    if here == ROOT / "dcm_torchrl":  # the checkout (editable install): its conf/, no copy
        assert Path(CONFIG_DIR) == CONF
        assert not (here / "conf").exists()


def test_the_package_list_is_complete():
    """``packages`` is a list (a mapped directory is not found by ``find``): every Python package
    under dcm_torchrl/, and the configs, mapped onto the repository's conf/."""
    python = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "dcm_torchrl").rglob("__init__.py")
    }
    assert set(setuptools_config()["packages"]) == python | {"dcm_torchrl.conf"}
    assert source_dir("dcm_torchrl.conf") == CONF


def test_every_conf_yaml_is_package_data():
    declared = set()
    for package, patterns in setuptools_config()["package-data"].items():
        if package != "dcm_torchrl.conf":
            continue
        directory = source_dir(package)
        for pattern in patterns:
            declared |= {
                p.relative_to(CONF).as_posix() for p in directory.glob(pattern) if p.is_file()
            }
    assert conf_yamls() and declared == conf_yamls()


def test_a_user_config_dir_adds_to_the_packaged_configs(tmp_path, train_py, capsys):
    """README: ``dcm-train --config-dir <dir> preset=<mine>``, a file of the user's own next to
    the packaged groups (the same holds for ``hydra.searchpath=[file://<dir>]``)."""
    (tmp_path / "preset").mkdir()
    (tmp_path / "preset" / "mine.yaml").write_text("# @package _global_\nalgo:\n  alpha: 0.42\n")
    train_py("--config-dir", tmp_path, "env=box_pushing", "preset=mine", "--cfg", "job")
    job = capsys.readouterr().out
    assert "alpha: 0.42" in job and "name: box_pushing" in job


def can_build_wheels() -> bool:
    try:
        from setuptools.command import bdist_wheel  # noqa: F401 (setuptools >= 70.1)
    except ImportError:
        try:
            import wheel  # noqa: F401
        except ImportError:
            return False
    return True


@pytest.mark.skipif(not can_build_wheels(), reason="setuptools cannot build wheels here")
def test_the_wheel_holds_every_conf_yaml_and_module(tmp_path):
    """``pip wheel`` of a copy of the project (the checkout gets no build/ of it): the wheel has
    every module of dcm_torchrl/ and every conf/ YAML under dcm_torchrl/conf/. Skipped when the
    build takes longer than WHEEL_BUILD_LIMIT_S (.ci/run builds the wheel anyway)."""
    project = tmp_path / "project"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("dcm_torchrl", "conf"):
        shutil.copytree(ROOT / name, project / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, project / name)
    command = [sys.executable, "-m", "pip", "wheel", str(project), "--no-deps"]
    command += ["--no-build-isolation", "--no-index", "-q", "-w", str(tmp_path / "wheel")]
    try:
        build = subprocess.run(command, capture_output=True, text=True, timeout=WHEEL_BUILD_LIMIT_S)
    except subprocess.TimeoutExpired:
        pytest.skip(f"the wheel build took over {WHEEL_BUILD_LIMIT_S} s; .ci/run checks it")
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "wheel").glob("dcm_torchrl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {
        n.removeprefix("dcm_torchrl/conf/") for n in names if n.startswith("dcm_torchrl/conf/")
    } == conf_yamls()
    modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "dcm_torchrl").rglob("*.py")}
    assert modules <= names
    assert "dcm_torchrl/native/moving_target_step.cpp" in names  # built at first use
