"""The command line as a lab uses it: the operator flow from a second shell with only
``HANDLE_CONNECT`` set, messages that say what to check, help for everything, the version,
usage errors, quiet ends (a closed pipe, a client's shutdown) and success lines."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from acq_console.main import build_parser, main
from tests.support.zenoh_router import free_port, handle, lab, procs, router_endpoint, wait_until, zrouter  # noqa: F401

REPO = Path(__file__).resolve().parent.parent
RUST_OR_KEYS = re.compile(r"\.rs:\d+|/\.cargo/|handle/coord/cmd|handle/clients/|\.part\b")
CLOCK_TIME = re.compile(r"\d\d:\d\d:\d\d\.\d\d\d")


def handle_script() -> str:
    path = shutil.which("handle") or str(Path(sys.executable).with_name("handle"))
    assert Path(path).exists(), "the handle script is installed with the package"
    return path


def second_shell(*args: str, cwd, connect: str | None = None, timeout: float = 120, **env: str):
    """``handle ARGS`` as a user runs it in another shell: the console script, its own folder,
    no HANDLE_* settings but the ones given."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("HANDLE_")}
    if connect:
        base["HANDLE_CONNECT"] = connect
    return subprocess.run([handle_script(), *args], cwd=cwd, env={**base, **env}, capture_output=True, text=True,
                          timeout=timeout)


# -- one way to say where the coordinator is ------------------------------------------------
def test_operator_flow_from_a_second_shell_with_only_handle_connect(lab, tmp_path):
    lab.start_server()
    lab.start_client("glove")
    shell = tmp_path / "elsewhere"
    shell.mkdir()
    wait_until(lambda: "glove" in second_shell("status", cwd=shell, connect=lab.endpoint).stdout, 15, "glove listed")
    st = second_shell("status", cwd=shell, connect=lab.endpoint)
    assert st.returncode == 0, st.stderr
    assert st.stdout.startswith("session s1  runs 0  no run in progress") and "cyberglove" in st.stdout

    start = second_shell("run", "start", "--name", "pour", "--at", "+0.3s", cwd=shell, connect=lab.endpoint)
    assert start.returncode == 0, start.stderr
    assert re.search(r"run 1 'pour' of session s1: start at " + CLOCK_TIME.pattern, start.stdout)
    assert re.search(r"glove\s+ok  starts at " + CLOCK_TIME.pattern + " on its own clock", start.stdout)
    # while recording, samples are counted per stream, never summed over streams
    wait_until(lambda: re.search(r"run 1: joints \d+ samples written",
                                 second_shell("status", cwd=shell, connect=lab.endpoint).stdout), 15, "run counts")
    note = second_shell("run", "note", "subject 3, left hand", cwd=shell, connect=lab.endpoint)
    assert note.returncode == 0 and note.stdout.strip() == "note added to run 1 of session s1"
    stop = second_shell("run", "stop", "--at", "+0.3s", cwd=shell, connect=lab.endpoint)
    assert stop.returncode == 0, stop.stdout + stop.stderr
    assert re.search(r"glove\s+complete\s+closed clean; cyberglove/joints: \d+", stop.stdout)

    late = second_shell("run", "note", "forgot this", cwd=shell, connect=lab.endpoint)
    assert late.returncode == 1 and late.stdout == ""
    assert late.stderr.strip() == ("handle run: error: the coordinator refused: no run in progress (the last was "
                                   "run 1, stopped): a note annotates the current run; start one with "
                                   "'handle run start'")
    notes = json.loads((Path(lab.server_dir) / "s1" / "session.json").read_text())["runs"][0]["notes"]
    assert [n["text"] for n in notes] == ["subject 3, left hand"]

    got = second_shell("collect", cwd=shell, connect=lab.endpoint)
    assert got.returncode == 0, got.stdout + got.stderr
    folder = os.path.abspath(os.path.join(lab.server_dir, "s1"))
    lines = got.stdout.splitlines()  # DATA: the server's --data (its absolute paths stay off the network)
    assert lines[0] == "collect session s1 into DATA/s1 (on the coordinator's machine):"
    assert lines[-1] == "2 copied; the session's files are in DATA/s1"
    assert sorted(os.listdir(os.path.join(folder, "run-001"))) == ["glove.mcap", "glove.xml"]
    assert not RUST_OR_KEYS.search(st.stdout + start.stdout + stop.stdout + got.stdout + late.stderr)
    assert not re.search(r"\b1[6-9]\d{17}\b", st.stdout + start.stdout + stop.stdout), "raw nanoseconds"

    # human times in the logs: clock times, no raw nanoseconds
    client_log = lab.clients["glove"].log()
    assert re.search(r"glove: start at " + CLOCK_TIME.pattern + " coordinator time, " + CLOCK_TIME.pattern
                     + " on this clock", client_log), client_log
    server_log = lab.server.log()
    assert re.search(r"run 1 pour: start at " + CLOCK_TIME.pattern, server_log)
    assert re.search(r"run 1 stopped at " + CLOCK_TIME.pattern, server_log)
    assert re.match(r"\d{4}-\d\d-\d\d " + CLOCK_TIME.pattern + " INFO ", server_log)
    assert not re.search(r"\b1[6-9]\d{17}\b", client_log + server_log), "raw nanosecond times in a log"


def test_connect_comes_from_option_then_environment_then_config(tmp_path, monkeypatch):
    from acq_common.zenoh_config import load_config, settings_from

    (tmp_path / "lab.toml").write_text('[zenoh]\nconnect = ["tcp/from-config:7447"]\n')

    def settings(connect=None, config=None):
        args = argparse.Namespace(connect=connect, config=config)
        conf, base = load_config(args)
        return settings_from(args, conf, base)

    monkeypatch.delenv("HANDLE_CONNECT", raising=False)
    monkeypatch.delenv("HANDLE_CONFIG", raising=False)
    assert settings().where() == "tcp/127.0.0.1:7447 (the default; set HANDLE_CONNECT or --connect)"
    assert settings(config=str(tmp_path / "lab.toml")).connect == ["tcp/from-config:7447"]
    monkeypatch.setenv("HANDLE_CONFIG", str(tmp_path / "lab.toml"))
    assert settings().where() == "tcp/from-config:7447 ([zenoh] connect of the config)"
    monkeypatch.setenv("HANDLE_CONNECT", "tcp/lab-a:7447, tls/lab-b:7447")
    assert settings().where() == "tcp/lab-a:7447, tls/lab-b:7447 (HANDLE_CONNECT)"
    assert settings(connect=["tcp/given:1"]).where() == "tcp/given:1 (--connect)"
    monkeypatch.delenv("HANDLE_CONNECT")
    (tmp_path / "server.toml").write_text('[server]\ndata = "d"\n[zenoh]\nlisten = ["tcp/0.0.0.0:7450", "tcp/10.1.2.3:7451"]\n')
    monkeypatch.setenv("HANDLE_CONFIG", str(tmp_path / "server.toml"))  # the coordinator's own file
    assert settings().where() == "tcp/127.0.0.1:7450, tcp/10.1.2.3:7451 ([zenoh] listen of the config)"


def test_nothing_at_the_endpoint_says_what_to_check(tmp_path):
    where = f"tcp/127.0.0.1:{free_port()}"
    done = second_shell("status", cwd=tmp_path, connect=where)
    assert done.returncode == 1 and done.stdout == ""
    assert done.stderr.startswith(f"handle status: error: cannot reach the coordinator at {where} (HANDLE_CONNECT): "
                                  "nothing accepted the connection. Check that 'handle server' runs on that machine")
    assert not RUST_OR_KEYS.search(done.stderr)
    done = second_shell("status", cwd=tmp_path)
    assert "tcp/127.0.0.1:7447 (the default; set HANDLE_CONNECT or --connect)" in done.stderr or done.returncode == 0


@pytest.mark.parametrize("bad", ["lab-server:7447", "foo"])
def test_an_endpoint_that_is_not_one(tmp_path, bad):
    done = second_shell("status", cwd=tmp_path, connect=bad)
    assert done.returncode == 1
    assert done.stderr.strip() == (f"handle status: error: endpoint '{bad}' (from HANDLE_CONNECT) is not an endpoint: "
                                   "write PROTOCOL/HOST:PORT, e.g. tcp/lab-server:7447 or tls/lab-server:7447")
    client = second_shell("client", "rubik", "--can-interface", "virtual", "--can-channel", "x", "--data",
                          str(tmp_path / "d"), cwd=tmp_path, connect=bad)
    assert client.returncode == 1 and f"endpoint '{bad}' (from HANDLE_CONNECT)" in client.stderr


def test_something_that_is_not_a_coordinator_answers(zrouter, router_endpoint):
    code, out, err = handle("status", "--connect", router_endpoint, "--timeout", "0.5")
    assert code == 1 and out == ""
    assert err.strip() == (f"handle status: error: no coordinator answered at {router_endpoint} (--connect) within "
                           "0.5 s: something accepted the connection, but it is not a 'handle server' of this lab "
                           "(check the address and port, and --prefix if the lab sets one), or it is busy (a longer "
                           "--timeout waits more)")


def test_a_refusal_carries_the_coordinators_words_only(lab):
    lab.start_server()
    code, out, err = handle("run", "stop", "--connect", lab.endpoint)
    assert code == 1 and out == ""
    assert err.startswith("handle run: error: the coordinator refused: ") and not RUST_OR_KEYS.search(err)


def test_a_client_finds_the_coordinator_by_handle_connect(lab):
    lab.start_server()
    from replay.simulators import open_simulator

    sim = lab.sims["env"] = open_simulator("cyberglove", rate_hz=100).start()
    p = lab.start(["client", "cyberglove", "--id", "env", "--data", lab.client_dir("env"), "--port",
                   sim.driver_config["port"]], str(lab.tmp / "env.log"), {"HANDLE_CONNECT": lab.endpoint})
    p.wait_log("connected, device")
    wait_until(lambda: "env" in handle("status", "--connect", lab.endpoint)[1], 15, "env listed")


# -- usage errors and quiet ends ---------------------------------------------------------
def test_a_serial_client_without_port_is_a_usage_error(tmp_path):
    for device in ("cyberglove", "polhemus", "tekscan", "sensing_can"):
        done = second_shell("client", device, "--data", str(tmp_path), cwd=tmp_path, timeout=60)
        assert done.returncode == 2, done.stderr
        assert done.stderr.splitlines()[-1] == (
            f"handle client: error: the {device} client reads a serial port: give --port (e.g. /dev/ttyUSB0, "
            "/dev/rfcomm0 or socket://host:port) or port in the [device] table of the config")
        assert "starting" not in done.stderr


def test_a_client_stopped_while_its_stdin_is_open_ends_cleanly(tmp_path):
    """The local lab starts clients with --exit-with-stdin and a pipe it keeps open; a SIGTERM
    then ends the interpreter while the stdin watcher is blocked in its read. A buffered read
    holds the reader's lock there and the process died in _enter_buffered_busy."""
    from replay.simulators import open_simulator

    sim = open_simulator("cyberglove", rate_hz=100).start()
    log = tmp_path / "client.log"
    try:
        with open(log, "wb") as out:
            p = subprocess.Popen([sys.executable, "-m", "acq_console.main", "client", "cyberglove", "--port",
                                  sim.driver_config["port"], "--connect", f"tcp/127.0.0.1:{free_port()}", "--data",
                                  str(tmp_path / "d"), "--exit-with-stdin"], cwd=REPO, stdin=subprocess.PIPE,
                                 stdout=out, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: "starting" in log.read_text(), 30, "the client starting")
            p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
            p.stdin.close()
    finally:
        sim.stop()
    text = log.read_text()
    assert "Fatal Python error" not in text and "Traceback" not in text, text
    assert rc == 0


def test_output_into_a_closed_pipe_ends_quietly(tmp_path):
    from tests.test_importers import synth_file

    src = synth_file(tmp_path / "a.mcap", "polhemus", seconds=0.5)
    read_end, write_end = os.pipe()
    os.close(read_end)  # like `handle inspect FILE | head` once head has gone
    try:
        for args in (["inspect", str(src)], ["inspect", str(src), "--json"], ["--help"]):
            done = subprocess.run([handle_script(), *args], stdout=write_end, stderr=subprocess.PIPE, text=True,
                                  timeout=60)
            assert "Traceback" not in done.stderr and "BrokenPipeError" not in done.stderr, done.stderr
            assert done.stderr == ""
    finally:
        os.close(write_end)


# -- help, version, one spelling ---------------------------------------------------------
def _parsers(parser: argparse.ArgumentParser, path: str = "handle"):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path} {name}")


def test_every_command_and_option_is_described():
    missing = []
    for path, parser in _parsers(build_parser()):
        if not parser.description:
            missing.append(f"{path}: no description")
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not action.help:
                missing.append(f"{path} {action.option_strings or action.dest}: no help")
    assert missing == []


def test_one_spelling_for_using_what_is_intact():
    flags = {f for _, p in _parsers(build_parser()) for a in p._actions for f in a.option_strings}
    assert "--no-strict" in flags and "--lenient" not in flags
    for path, parser in _parsers(build_parser()):
        for action in parser._actions:
            if "--no-strict" in action.option_strings:
                assert action.dest == "strict", path


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out == f"handle {version('handle-acq')}\n"
    done = second_shell("--version", cwd=REPO)
    assert done.returncode == 0 and done.stdout == f"handle {version('handle-acq')}\n"


def test_help_says_what_collect_writes_and_how_to_find_the_coordinator():
    done = second_shell("collect", "--help", cwd=REPO)
    text = " ".join(done.stdout.split())
    assert "DATA/SESSION/run-NNN/CLIENT.xml|.mcap (DATA is the --data of 'handle server', on its machine)" in text
    assert "$HANDLE_CONNECT (e.g. tcp/lab-server:7447)" in text


# -- setup ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_setup_shows_no_build_backend_warning(tmp_path):
    """scripts/setup's editable install, into a scratch virtualenv: setuptools' notice that an
    editable install is one is filtered, and the build gives no other warning (a package
    listed in pyproject.toml but absent was one)."""
    text = (REPO / "scripts" / "setup").read_text()
    filt = re.search(r'^EDITABLE_NOTICE_FILTER="([^"]+)"$', text, re.M).group(1)
    assert 'PYTHONWARNINGS="$EDITABLE_NOTICE_FILTER" .venv/bin/python -m pip install -q -e' in text
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    env = {**os.environ, "PYTHONWARNINGS": filt}
    done = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                           "--no-deps", "-e", str(REPO)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "BuildBackendWarning" not in done.stderr and "warnings.warn" not in done.stderr, done.stderr


# -- the default demo ------------------------------------------------------------------------
def test_primitives_read_in_words():
    from formats.regions import time_shares

    labels = ["Primitive_1"] * 7 + ["Primitive_7"] * 3
    assert time_shares(labels) == "pinch 70 %, no contact 30 %"
    assert time_shares(["Primitive_3", "lift", "lift"]) == "power 33 %, lift 67 %"
    assert time_shares([]) == "nothing"


def _counts(text: str) -> dict[str, int]:
    """``tekscan 4000, cyberglove 800`` -> {"tekscan": 4000, "cyberglove": 800}."""
    return {name: int(n) for name, n in (part.split()[:2] for part in text.split(", "))}


@pytest.mark.slow
def test_the_default_demo_is_the_grasp_world_in_words_with_progress_in_a_log(tmp_path):
    out = tmp_path / "demo"
    done = second_shell("demo", "--devices", "tekscan,cyberglove,rubik", "--out", str(out), cwd=tmp_path,
                        timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    text = done.stdout  # a pipe, not a terminal
    assert "2 run(s) of 8 s" in text and "scenario grasp: the hand holds seven grasp primitives" in text
    for run in (1, 2):
        ticks = [(float(m.group(1)), _counts(m.group(2))) for m in
                 re.finditer(rf"^  run {run}:\s+(\d+\.\d) s of 8 s  samples so far: (.*)$", text, re.M)]
        assert len(ticks) >= 2, text  # every 2 s of an 8-s run, whatever the load
        # the default demo's two cameras beside the devices chosen
        assert all(set(c) == {"tekscan", "cyberglove", "rubik", "cam-left", "cam-right"} for _, c in ticks), text
        assert ticks[-1][0] > ticks[0][0] and ticks[-1][1]["tekscan"] > ticks[0][1]["tekscan"] > 0
        recorded = re.search(rf"^  run {run} recorded: (.*) samples$", text, re.M)
        assert recorded and set(_counts(recorded.group(1))) == {"tekscan", "cyberglove", "rubik", "cam-left",
                                                                "cam-right"}, text
        assert _counts(recorded.group(1))["tekscan"] >= ticks[-1][1]["tekscan"]
    assert re.search(r"models: grasp, run 2: the hand held pinch \d+ %, .* of the time", text)
    assert re.search(r"models: grasp, run 2: the model recognised [a-z]+ \d+ %", text)
    assert re.search(r"models: grasp: right grasp in \d+ % of the \d+ windows of 250 ms", text)
    assert "Primitive_" not in text and "skipped" not in text
    logs = {p.name: p.read_text() for p in (out / "logs").iterdir()}
    assert {"tekscan.log", "cyberglove.log", "rubik.log"} <= set(logs)  # the cube: a client and its simulator in one host
    for name, log in logs.items():
        assert "Fatal Python error" not in log and "Traceback" not in log, f"{name}:\n{log}"


def test_a_file_collect_cannot_write_is_named_not_its_temporary_part(lab):
    lab.start_server()
    lab.start_client("left")
    wait_until(lambda: "left" in handle("status", "--connect", lab.endpoint)[1], 15, "left listed")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.5s")[0] == 0
    blocker = Path(lab.server_dir) / "s1" / "run-001"
    blocker.parent.mkdir(parents=True, exist_ok=True)
    blocker.write_text("not a folder")  # the run's folder cannot be made
    code, out, err = handle("collect", "--connect", lab.endpoint)
    assert code == 1
    assert re.search(r"left\s+run-001/left\.xml\s+error\s+\d+ B  <-- cannot write DATA/s1/run-001/left\.xml: "
                     r"File exists \(run collect again to resume\)", out), out
    assert ".part" not in out and "2 file(s) or client(s) failed" in err
