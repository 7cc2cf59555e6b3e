"""The core install: what ``pip install handle-acq`` gives a device computer, and no more.

One fresh virtualenv (outside the checkout, so nothing of the source tree is on its path)
gets the project's wheel without extras; a client records a run there, a command that
needs an extra names it, and the project's packages import beside a user's own modules.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv

import pytest

from importers import load
from replay.processes import REPO

HEAVY = ("pandas", "pyarrow", "matplotlib", "pynwb", "dask", "distributed", "foxglove")


def _run(cmd: list[str], cwd: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")})


@pytest.fixture(scope="module")
def core_venv(tmp_path_factory) -> str:
    """A virtualenv with only the core install of this checkout's wheel; its bin folder."""
    root = tmp_path_factory.mktemp("core")
    # setuptools builds inside the source folder (build/, *.egg-info): build from a copy
    source = root / "source"
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", ".cache", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis"))
    wheels = root / "wheels"
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(source)], str(root))
    assert built.returncode == 0, built.stderr
    (wheel,) = wheels.glob("handle_acq-*.whl")
    venv.create(root / "venv", with_pip=True)
    bin_dir = str(root / "venv" / "bin")
    installed = _run([f"{bin_dir}/python", "-m", "pip", "install", "-q", str(wheel)], str(root))
    assert installed.returncode == 0, installed.stderr
    return bin_dir


def test_the_core_install_brings_none_of_the_heavy_packages(core_venv):
    probe = "import importlib.util as u; print(' '.join(m for m in %r if u.find_spec(m)))" % (HEAVY,)
    found = _run([f"{core_venv}/python", "-c", probe], os.path.dirname(core_venv))
    assert found.returncode == 0, found.stderr
    assert found.stdout.split() == []


def test_a_client_records_a_run_with_only_the_core_install(core_venv, tmp_path):
    out = tmp_path / "demo"
    demo = _run([f"{core_venv}/handle", "demo", "--devices", "cyberglove", "--scenario", "none", "--no-models",
                 "--cameras", "0", "--runs", "1", "--seconds", "2", "--out", str(out)], str(tmp_path), timeout=300)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    files = sorted(p for p in out.rglob("run-001/*") if p.suffix in (".xml", ".mcap"))
    assert {p.suffix for p in files} == {".xml", ".mcap"}, demo.stdout
    for path in files:
        samples = sum(len(data) for data in load(path).streams.values())
        assert samples > 100, f"{path}: {samples} samples"


def test_a_command_that_needs_an_extra_names_it(core_venv, tmp_path):
    layout = _run([f"{core_venv}/handle", "live", "--write-layout", str(tmp_path / "layout.json")], str(tmp_path))
    assert layout.returncode == 1, layout.stdout + layout.stderr
    assert "pip install 'handle-acq[live]'" in layout.stderr
    assert "Traceback" not in layout.stderr
def test_the_packages_import_beside_a_users_own_models_protocols_and_synthetic(core_venv, tmp_path):
    """Generic top-level names (models, protocols, synthetic) would collide with a user's
    modules: the project's own are acq_models, acq_wire and acq_synthetic."""
    for name in ("models", "protocols", "synthetic"):
        (tmp_path / f"{name}.py").write_text("WHO = 'the user'\n")
    probe = ("import models, protocols, synthetic\n"
             "import acq_models.grasp, acq_wire.cyberglove, acq_synthetic.signals, replay.lab\n"
             "assert models.WHO == protocols.WHO == synthetic.WHO == 'the user'\n"
             "print(acq_models.grasp.__name__, acq_wire.cyberglove.__name__, acq_synthetic.signals.__name__)\n")
    both = _run([f"{core_venv}/python", "-c", probe], str(tmp_path))
    assert both.returncode == 0, both.stderr
    assert both.stdout.split() == ["acq_models.grasp", "acq_wire.cyberglove", "acq_synthetic.signals"]


def test_the_wheel_lists_every_package_of_the_tree():
    """A package missing from pyproject.toml's list would be missing from every install."""
    import tomllib

    from setuptools import find_namespace_packages

    listed = set(tomllib.loads(open(os.path.join(REPO, "pyproject.toml")).read())["tool"]["setuptools"]["packages"])
    found = {p for p in find_namespace_packages(REPO, exclude=["tests*", "bench*", "build*", "scripts*", "docs*"])
             if os.path.exists(os.path.join(REPO, *p.split("."), "__init__.py"))}
    assert found - listed == set(), f"packages not in pyproject.toml: {sorted(found - listed)}"
