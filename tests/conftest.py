"""Suite-wide setup."""

import os
import signal
import subprocess

import pytest
from hypothesis import settings

from tests.support.load import busy_processes

TIMING_LOAD = 2  # busy processes a timing test brings along (one per core of a 2-core CI machine)


def pytest_addoption(parser):
    parser.addoption("--load", type=int, default=int(os.environ.get("HANDLE_TEST_LOAD", "0") or 0), metavar="N",
                     help="keep N busy processes running for the whole test run, to check that every "
                          "timing claim holds on a loaded machine (default: $HANDLE_TEST_LOAD or 0)")


@pytest.fixture(scope="session", autouse=True)
def machine_load(request):
    """The ``--load N`` busy processes, started before the first test and killed after the last."""
    n = request.config.getoption("--load")
    if n < 0:
        raise pytest.UsageError(f"--load must be 0 or more, not {n}")
    with busy_processes(n) as procs:
        yield procs


@pytest.fixture
def busy():
    """Two busy processes for one test: a timing claim that must hold on a loaded machine."""
    with busy_processes(TIMING_LOAD) as procs:
        yield procs


def pytest_configure(config):
    # A shell that starts the tests in the background (`scripts/test &`, or a CI runner that
    # does) leaves SIGINT ignored, and an ignored signal stays ignored in every process started
    # from here: the Ctrl-C tests would then meet programs that cannot be interrupted. A
    # handler, unlike "ignore", is reset to the default in a child, as a terminal's shell does.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


# `pytest --hypothesis-profile=stress tests/test_polhemus.py`: twenty times the examples, to
# look for rare inputs a parser mishandles before CI's random draw does
settings.register_profile("stress", max_examples=2000, deadline=None)


@pytest.fixture
def tiny_disk(tmp_path):
    """A 192 KiB tmpfs as the client's data folder (a real ENOSPC); unmounted at the end."""
    where = tmp_path / "client-left"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=192k", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)
