"""Faults with real processes: a client killed mid-run, the coordinator killed and
restarted mid-run, a client whose disk fills up, and TLS / user-password security."""

from __future__ import annotations

import datetime
import json
import os
import resource
import subprocess
import sys

import numpy as np
import pytest

from importers import load
from tests.support.zenoh_router import REPO, endpoint, handle, lab, procs, wait_until  # noqa: F401  (fixtures)

STREAM = "cyberglove/joints"


def _status(lab, *extra) -> dict:
    code, out, err = handle("status", "--connect", lab.endpoint, "--json", "--timeout", "5", *extra)
    assert code == 0, err
    return json.loads(out)


def _client(lab, cid) -> dict:
    return _status(lab)["clients"].get(cid) or {}


def _wait_state(lab, cid, state, timeout=15.0):
    wait_until(lambda: _client(lab, cid).get("state") == state, timeout, f"{cid} {state}")


def _received(lab, cid) -> int:
    return (_client(lab, cid).get("status") or {}).get("received", {}).get(STREAM, 0)


def _run_file(lab, cid, sfx, run="run-001"):
    return os.path.join(lab.client_dir(cid), "s1", run, f"{cid}.{sfx}")


def test_client_killed_mid_run_is_lost_files_import_and_it_rejoins(lab):
    lab.start_server()
    lab.start_client("left")
    lab.start_client("right")
    _wait_state(lab, "left", "idle")
    _wait_state(lab, "right", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    _wait_state(lab, "left", "recording")
    # let it record for more than a second, so the writers have flushed
    start_count = _received(lab, "left")
    wait_until(lambda: _received(lab, "left") > start_count + 150, 10, "1.5 s of samples")
    lab.clients["left"].kill()
    _wait_state(lab, "left", "lost", timeout=5)  # liveliness token gone with the process
    code, out, _ = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 3 and "left" in out and "incomplete" in out and "FAILED" in out  # the operator sees it
    assert "right" in out and "closed clean" in out
    run = json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"][0]
    assert run["clients"]["left"]["alive"] is False and "client lost" in run["clients"]["left"]["error"]
    assert [e["event"] for e in run["clients"]["left"]["events"]] == ["lost"]
    assert "events" not in run["clients"]["right"]
    for sfx in ("xml", "mcap"):
        rec = load(_run_file(lab, "left", sfx), strict=False)
        t = rec.streams[STREAM].t_ns
        assert len(t) > 50, f"{sfx}: too few samples survived the crash"
        assert rec.footer is None or rec.footer.closed != "clean"
    # the restarted client rejoins; its old files are left as they were
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert _client(lab, "left")["joins"] == 2
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.5s")
    assert code == 0, out + err
    assert load(_run_file(lab, "left", "mcap", "run-002")).footer.closed == "clean"
    # collect flags the files the kill cut, in its output and its exit code
    code, out, err = handle("collect", "--connect", lab.endpoint)
    assert code == 3, out + err
    rows = {ln.split()[1]: ln for ln in out.splitlines() if ln.startswith("  ") and len(ln.split()) > 2}
    for sfx in ("xml", "mcap"):
        assert "NOT CLOSED CLEANLY (cut" in rows[f"run-001/left.{sfx}"], out
        assert "NOT CLOSED" not in rows[f"run-002/left.{sfx}"] + rows[f"run-001/right.{sfx}"], out
    assert "did not close cleanly" in err


def test_coordinator_killed_and_restarted_mid_run(lab):
    lab.start_server()
    lab.start_client("left")
    lab.start_client("right")
    _wait_state(lab, "left", "idle")
    _wait_state(lab, "right", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--name", "long", "--at", "+0.2s")[0] == 0
    _wait_state(lab, "left", "recording")
    lab.server.kill()
    size = os.path.getsize(_run_file(lab, "left", "mcap"))
    # the clients keep recording without a coordinator
    wait_until(lambda: os.path.getsize(_run_file(lab, "left", "mcap")) > size + 2000, 10, "recording to go on")
    lab.start_server(session=None)  # a new coordinator that does not know the session
    _wait_state(lab, "left", "recording", timeout=20)
    _wait_state(lab, "right", "recording", timeout=20)
    st = _status(lab)
    assert st["session"] == "s1" and st["run"]["number"] == 1 and st["run"]["name"] == "long"
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out + err
    for cid in ("left", "right"):
        for sfx in ("xml", "mcap"):
            rec = load(_run_file(lab, cid, sfx))
            assert rec.footer.closed == "clean"
            # no sample lost while the coordinator was down (seconds): an unbroken sequence, no drops,
            # and no stamp gap near the outage (read-time stamps alone may lag ~0.1 s on a busy host)
            seq, t = rec.streams[STREAM].seq, rec.streams[STREAM].t_ns
            assert (np.diff(seq) == 1).all() and rec.footer.dropped == 0, f"{cid}.{sfx}: samples lost"
            gaps = (t[1:] - t[:-1]).max()
            assert gaps < 500_000_000, f"{cid}.{sfx}: a {gaps / 1e6:.0f} ms hole while the coordinator was down"
    runs = json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"]
    assert [r["state"] for r in runs] == ["stopped"]


def _limit_file_size(limit: int):
    def apply():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_disk_full_closes_files_with_a_clear_error(lab):
    # A file-size limit (RLIMIT_FSIZE in the client process) fails every write past it with EFBIG.
    lab.start_server()
    lab.start_client("left", preexec_fn=_limit_file_size(60_000))
    _check_write_error_bookkeeping(lab, "file size limit reached")


def test_a_really_full_disk_closes_files_and_every_count_is_what_they_hold(tiny_disk, lab):
    lab.start_server()
    lab.start_client("left")
    _check_write_error_bookkeeping(lab, "disk full", whole=True)
    assert not [p for p in os.listdir(tiny_disk) if p.endswith(".reserve")]  # the reserve was given up


def test_a_disk_that_fills_during_an_mcap_write_leaves_a_whole_file(tiny_disk):
    """A disk that fills part way through a chunk's write takes only part of it, with no error
    (a short write; the file is unbuffered): the rest is written or fails, the part-written chunk
    is cut off, and once there is room again the file closes whole, every sample of the chunks
    before it there (before, the next records followed the cut chunk: 'unknown opcode')."""
    from acq_common.errors import FormatError
    from formats.frames import FrameBlock
    from formats.mcap.writer import McapWriter
    from formats.meta import Header

    stream = "cyberglove/joints"
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000
    path = tiny_disk / "g.mcap"
    w = McapWriter(path, Header("cyberglove", [stream], client_id="g", session_id="s", run_id="run-001"),
                   background_flush=False)

    def block(k: int, n: int) -> FrameBlock:
        t = t0 + 10_000_000 * np.arange(k, k + n)
        return FrameBlock(stream, t, np.arange(k, k + n), rng.integers(1, 255, (n, 22)).astype(np.uint8))

    w.write_block(block(0, 100))
    w.flush()
    whole = os.path.getsize(path)
    filler = tiny_disk / "filler"
    with open(filler, "wb", buffering=0) as f:  # the disk full, then one page of it free again
        try:
            while f.write(b"\0" * 4096):
                pass
        except OSError:
            pass
    os.truncate(filler, max(0, os.path.getsize(filler) - 4096))
    w.write_block(block(100, 2000))  # random values: a chunk of ~50 KB, compressed
    with pytest.raises(FormatError, match="No space left on device"):
        w.flush()
    assert os.path.getsize(path) == whole  # the part-written chunk is cut off
    os.remove(filler)
    w.drop_buffered()  # the client gives up the samples it could not write
    w.close(closed="disk_full", reason="disk full")
    got = load(path).streams[stream]  # strict: a whole file
    np.testing.assert_array_equal(got.seq, np.arange(100))


def _check_write_error_bookkeeping(lab, why: str, *, whole: bool = False) -> None:
    """After a write error: footers, manifest, run stop output and the files' contents agree.

    ``whole``: both files must also close with their footer (a full disk frees the client's
    reserve for the closing records; a per-file size limit cannot be helped so).
    """
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    wait_until(lambda: _client(lab, "left").get("state") == "error", 60, "the write error")
    st = _client(lab, "left")["status"]
    assert why in st["error"]
    assert st["last_run"]["closed"] == "disk_full"
    code, out, _ = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.1s")
    assert "disk_full" in out and code == 3 and "incomplete" in out
    entry = json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"][0]["clients"]["left"]
    both = entry["counts"][STREAM]["count"]
    assert f"{STREAM}: {both}" in out  # what run stop printed is what the manifest holds
    held_by = {}
    for sfx in ("xml", "mcap"):
        path = _run_file(lab, "left", sfx)
        rec = load(path, strict=False)
        held = held_by[sfx] = len(rec.streams[STREAM].t_ns)
        assert held > 10
        reported = entry["file_counts"][f"run-001/left.{sfx}"][STREAM]
        assert held == reported, f"{sfx}: the file holds {held} samples, the manifest says {reported}"
        assert f"left.{sfx} {held}" in out, out
        assert rec.footer is not None or not whole, f"{sfx}: no footer: {rec.problems}"
        if rec.footer is not None:  # closed cleanly: the footer says why, and the file reads strictly
            assert rec.footer.closed == "disk_full"
            assert rec.footer.streams[STREAM].count == held, f"{sfx}: footer {rec.footer.streams[STREAM].count}"
            assert len(load(path).streams[STREAM].t_ns) == held
    assert both == min(held_by.values())  # the counts say what both files hold
    with open(_run_file(lab, "left", "xml"), "rb") as f:
        assert f.read().endswith(b"\n")  # rolled back to the last whole line, never a cut one
    assert lab.clients["left"].p.poll() is None  # the client survives and can be told to record elsewhere


# -- security ------------------------------------------------------------------------------
def _certs(tmp_path):
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("test lab CA")).issuer_name(name("test lab CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(name("localhost")).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    paths = {k: str(tmp_path / f"{k}.pem") for k in ("ca", "cert", "key", "other_ca")}
    open(paths["ca"], "wb").write(ca.public_bytes(serialization.Encoding.PEM))
    open(paths["cert"], "wb").write(cert.public_bytes(serialization.Encoding.PEM))
    open(paths["key"], "wb").write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                     serialization.NoEncryption()))
    ckey = ec.generate_private_key(ec.SECP256R1())
    ccert = (x509.CertificateBuilder().subject_name(name("operator")).issuer_name(ca.subject)
             .public_key(ckey.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
             .sign(ca_key, hashes.SHA256()))
    paths["client_cert"], paths["client_key"] = str(tmp_path / "client_cert.pem"), str(tmp_path / "client_key.pem")
    open(paths["client_cert"], "wb").write(ccert.public_bytes(serialization.Encoding.PEM))
    open(paths["client_key"], "wb").write(ckey.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                             serialization.NoEncryption()))
    other_key = ec.generate_private_key(ec.SECP256R1())
    other = (x509.CertificateBuilder().subject_name(name("other CA")).issuer_name(name("other CA"))
             .public_key(other_key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=1))
             .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
             .sign(other_key, hashes.SHA256()))
    open(paths["other_ca"], "wb").write(other.public_bytes(serialization.Encoding.PEM))
    return paths


def test_tls_and_password_right_credentials_connect_wrong_refused(lab, tmp_path):
    pytest.importorskip("cryptography")
    certs = _certs(tmp_path)
    (tmp_path / "users.txt").write_text("glove:right-horse\noperator:battery-staple\n")
    (tmp_path / "op.pw").write_text("battery-staple\n")
    (tmp_path / "bad.pw").write_text("wrong\n")
    (tmp_path / "glove.pw").write_text("right-horse\n")
    lab.endpoint = endpoint(proto="tls")
    lab.start_server("--tls-cert", certs["cert"], "--tls-key", certs["key"],
                     "--dictionary", str(tmp_path / "users.txt"))
    good = ["--tls-ca", certs["ca"], "--user", "operator", "--password-file", str(tmp_path / "op.pw")]
    lab.start_client("left", "--tls-ca", certs["ca"], "--user", "glove", "--password-file", str(tmp_path / "glove.pw"))
    wait_until(lambda: "left" in _status(lab, *good)["clients"], 15, "the TLS client to register")
    code, out, _ = handle("status", "--connect", lab.endpoint, *good)
    assert code == 0 and "left" in out
    refused = [
        ["--tls-ca", certs["ca"], "--user", "operator", "--password-file", str(tmp_path / "bad.pw")],  # wrong password
        ["--tls-ca", certs["ca"]],  # no credentials
        ["--tls-ca", certs["other_ca"], "--user", "operator", "--password-file", str(tmp_path / "op.pw")],  # wrong CA
    ]
    for args in refused:
        code, _, err = handle("status", "--connect", lab.endpoint, "--timeout", "3", *args)
        assert code == 1 and "cannot reach the coordinator" in err and "credentials" in err, err
    code, _, err = handle("status", "--connect", lab.endpoint.replace("tls/", "tcp/"), "--timeout", "3", *good)
    assert code == 1  # plain TCP to a TLS listener


# -- network cut (hosts in network namespaces) -------------------------------------------------
@pytest.mark.netns
def test_network_cut_recording_goes_on_and_state_resyncs(tmp_path, procs):
    from replay.simulators import open_simulator
    from tests.support.netns import LabNetwork, netns_missing_reason

    reason = netns_missing_reason()
    if reason:
        pytest.skip(reason)
    conf = tmp_path / "lab.toml"
    conf.write_text("[zenoh]\nlease_ms = 2000\n")  # a silent link is declared lost after 2 s
    with LabNetwork(["coord", "c1"], subnet="10.231.9") as net, \
            open_simulator("cyberglove", rate_hz=100).start() as sim:
        ep = f"tcp/{net.addr['coord']}:7447"
        server = procs(["server", "--listen", ep, "--data", str(tmp_path / "server"), "--session", "s1",
                        "--config", str(conf), "--insecure-open-network"],  # the namespaces' private network
                       str(tmp_path / "server.log"), wrap=net.cmd("coord", []))
        server.wait_log("coordinator ready")
        client = procs(["client", "cyberglove", "--id", "c1", "--connect", ep, "--data", str(tmp_path / "c1"),
                        "--port", sim.driver_config["port"], "--config", str(conf)],
                       str(tmp_path / "c1.log"), wrap=net.cmd("c1", []))
        client.wait_log("connected, device")

        def operator(*args: str) -> subprocess.CompletedProcess:
            return net.run("coord", [sys.executable, "-m", "acq_console.main", *args, "--connect", ep,
                                     "--config", str(conf)], capture_output=True, text=True, cwd=REPO, timeout=60)

        def state() -> str:
            out = operator("status", "--json", "--timeout", "5")
            return (json.loads(out.stdout)["clients"].get("c1") or {}).get("state", "") if out.returncode == 0 else ""

        wait_until(lambda: state() == "idle", 20, "c1 registered", poll=0.2)
        assert operator("run", "start", "--at", "+0.2s").returncode == 0
        wait_until(lambda: state() == "recording", 10, "recording", poll=0.2)
        mcap = tmp_path / "c1" / "s1" / "run-001" / "c1.mcap"
        net.cut("c1")
        wait_until(lambda: state() == "lost", 15, "the cut to be noticed (lease expiry)", poll=0.2)
        size = mcap.stat().st_size
        wait_until(lambda: mcap.stat().st_size > size + 2000, 10, "recording to go on during the cut")
        net.mend("c1")
        wait_until(lambda: state() == "recording", 30, "c1 back, still recording", poll=0.2)
        out = operator("run", "stop", "--at", "+0.2s")
        assert out.returncode == 0, out.stdout + out.stderr
        rec = load(mcap)
        t = rec.streams[STREAM].t_ns
        assert rec.footer.closed == "clean" and (t[1:] - t[:-1]).max() < 100_000_000


def test_restarted_with_another_session_says_how_to_stop_the_run(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    lab.server.kill()
    from acq_server.session import SessionManifest

    other = SessionManifest.open(lab.server_dir, "s2")  # a session that already has runs: not taken over
    other.new_run(1, "earlier")["state"] = "stopped"
    other.save()
    lab.start_server(session="s2")
    wait_until(lambda: _client(lab, "left").get("state") == "recording", 20, "left seen recording")
    code, _, err = handle("run", "stop", "--connect", lab.endpoint)
    assert code == 1 and "left record session s1 run 1: restart the coordinator with --session s1" in err
    lab.server.terminate()
    lab.start_server(session="s1")
    wait_until(lambda: _client(lab, "left").get("state") == "recording", 20, "left seen recording")
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    assert load(_run_file(lab, "left", "xml")).footer.closed == "clean"


def test_mutual_tls_needs_a_client_certificate(lab, tmp_path):
    certs = _certs(tmp_path)
    lab.endpoint = endpoint(proto="tls")
    lab.start_server("--tls-cert", certs["cert"], "--tls-key", certs["key"], "--tls-ca", certs["ca"], "--mtls")
    mine = ["--tls-ca", certs["ca"], "--tls-cert", certs["client_cert"], "--tls-key", certs["client_key"], "--mtls"]
    code, out, err = handle("status", "--connect", lab.endpoint, "--timeout", "5", *mine)
    assert code == 0, err
    code, _, err = handle("status", "--connect", lab.endpoint, "--timeout", "3", "--tls-ca", certs["ca"])
    assert code == 1 and "cannot reach the coordinator" in err


def test_client_stopped_mid_run_closes_files_as_aborted(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    _wait_state(lab, "left", "recording")
    assert lab.clients["left"].terminate() == 0  # SIGTERM: an orderly shutdown
    for sfx in ("xml", "mcap"):
        rec = load(_run_file(lab, "left", sfx))  # strict: complete, with its footer
        assert rec.footer.closed == "aborted" and "shut down during the run" in rec.footer.reason
        assert rec.footer.streams[STREAM].count == len(rec.streams[STREAM].t_ns) > 0


def test_tls_and_password_from_config_files(lab, tmp_path):
    _certs(tmp_path)  # cert.pem, key.pem and ca.pem in tmp_path, named by the config files
    (tmp_path / "users.txt").write_text("operator:battery-staple\n")
    ep = endpoint(proto="tls")
    (tmp_path / "lab.toml").write_text(
        f'[server]\ndata = "labdata"\nsession = "cfg1"\n[zenoh]\nlisten = ["{ep}"]\n'
        f'[zenoh.tls]\ncertificate = "cert.pem"\nprivate_key = "key.pem"\n[zenoh.auth]\ndictionary_file = "users.txt"\n')
    (tmp_path / "op.toml").write_text(
        f'[zenoh]\nconnect = ["{ep}"]\n[zenoh.tls]\nroot_ca = "ca.pem"\n'
        '[zenoh.auth]\nuser = "operator"\npassword = "battery-staple"\n')
    server = lab.start(["server", "--config", str(tmp_path / "lab.toml")], str(tmp_path / "cfg-server.log"))
    server.wait_log("coordinator ready")
    code, out, err = handle("status", "--config", str(tmp_path / "op.toml"), "--timeout", "5")
    assert code == 0 and "session cfg1" in out, err
    assert os.path.exists(tmp_path / "labdata" / "cfg1" / "session.json")  # relative to lab.toml
    (tmp_path / "bad.toml").write_text((tmp_path / "op.toml").read_text().replace("battery-staple", "wrong"))
    code, _, err = handle("status", "--config", str(tmp_path / "bad.toml"), "--timeout", "3")
    assert code == 1 and "cannot reach the coordinator" in err
