"""Datasets at once: a study of several sessions converted and loaded on a process pool and
on a Dask local cluster gives, file for file, what the serial conversion gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from acq_common.errors import FormatError
from acq_console.main import main
from importers import load_session, load_sessions
from importers.batch import convert_many, find_recordings
from tests.test_importers import garble_middle, synth_file

# session -> run -> client -> (device, format)
STUDY = {
    "s1": {1: {"glove": ("cyberglove", "mcap"), "grip": ("tekscan", "mcap")},
           2: {"glove": ("cyberglove", "mcap"), "track": ("polhemus", "xml")}},
    "s2": {1: {"cube": ("rubik", "mcap"), "glove": ("cyberglove", "xml")}},
}


def make_study(root: Path) -> Path:
    seed = 0
    for sess, runs in STUDY.items():
        for number, clients in runs.items():
            run_dir = root / sess / f"run-{number:03d}"
            run_dir.mkdir(parents=True)
            for cid, (device, fmt) in clients.items():
                seed += 1
                synth_file(run_dir / f"{cid}.{fmt}", device, seconds=1.0, seed=seed, client_id=cid)
    return root


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    return make_study(tmp_path_factory.mktemp("study"))


@pytest.fixture(scope="module")
def dask_scheduler():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  scheduler_port=0, dashboard_address=None) as cluster:
        yield cluster.scheduler_address


def test_find_recordings_of_a_study(study):
    jobs = find_recordings([study])
    assert [j.rel for j in jobs] == ["s1/run-001/glove.mcap", "s1/run-001/grip.mcap", "s1/run-002/glove.mcap",
                                     "s1/run-002/track.xml", "s2/run-001/cube.mcap", "s2/run-001/glove.xml"]
    assert [j.rel for j in find_recordings([study / "s2", study / "s1" / "run-001" / "grip.mcap"])] == [
        "s2/run-001/cube.mcap", "s2/run-001/glove.xml", "grip.mcap"]
    with pytest.raises(FormatError, match="no recordings"):
        find_recordings([study / "s1" / "run-001" / ".."  / ".." / "s2" / "run-001"])
    with pytest.raises(FormatError, match="no such file or folder"):
        find_recordings([study / "nope"])


@pytest.mark.parametrize("fmt", ["xml", "mcap"])
def test_parallel_conversion_equals_serial_file_for_file(study, tmp_path, dask_scheduler, fmt):
    jobs = find_recordings([study])
    serial = convert_many(jobs, tmp_path / "serial", fmt, workers=1)
    pooled = convert_many(jobs, tmp_path / "pool", fmt, workers=2)
    dask = convert_many(jobs, tmp_path / "dask", fmt, scheduler=dask_scheduler)
    for outcomes in (serial, pooled, dask):
        assert [o.job for o in outcomes] == jobs and all(o.ok for o in outcomes), [o.error for o in outcomes]
        assert all(o.samples > 0 for o in outcomes)
    ref = tree(tmp_path / "serial")
    assert sorted(ref) == sorted(f"{j.rel.rsplit('.', 1)[0]}.{fmt}" for j in jobs)
    for other in ("pool", "dask"):
        got = tree(tmp_path / other)
        assert sorted(got) == sorted(ref)
        for name, data in ref.items():
            assert got[name] == data, f"{other}: {name} differs from the serial conversion"


def test_load_sessions_in_parallel_equals_load_session(study, dask_scheduler):
    for kw in ({"workers": 2}, {"scheduler": dask_scheduler}):
        sessions = load_sessions([study], **kw)
        assert [s.name for s in sessions] == ["s1", "s2"]
        for s in sessions:
            ref = load_session(study / s.name)
            assert sorted(s.runs) == sorted(ref.runs)
            for number, run in ref.runs.items():
                assert list(s[number].clients) == list(run.clients)
                assert s[number].alternates == run.alternates
                for cid, rec in run.clients.items():
                    got = s[number][cid]
                    assert got.header == rec.header and got.footer == rec.footer
                    for name, st in rec.streams.items():
                        assert np.array_equal(got.streams[name].t_ns, st.t_ns)
                        assert np.array_equal(got.streams[name].values, st.values)


def test_cli_converts_a_dataset_and_reports_each_failure(study, tmp_path, capsys):
    broken = tmp_path / "broken"
    make_study(broken)
    garble_middle(broken / "s1" / "run-001" / "grip.mcap", "mcap")
    rc = main(["convert", str(broken), str(tmp_path / "out"), "--to", "mcap", "--workers", "2"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert "converted 5 of 6 recordings to mcap" in out and "with 2 process(es)" in out and "1 FAILED" in out
    assert "grip.mcap" in err and "--no-strict" in err
    assert (tmp_path / "out" / "s2" / "run-001" / "glove.mcap").is_file()
    assert not (tmp_path / "out" / "s1" / "run-001" / "grip.mcap").exists()
    rc = main(["convert", str(broken), str(tmp_path / "out"), "--to", "mcap"])
    out, err = capsys.readouterr()
    assert rc == 1 and err.count("already exists") == 5  # nothing replaced without --force
    with pytest.raises(SystemExit) as info:
        main(["convert", str(broken), str(tmp_path / "x")])
    assert info.value.code == 2 and "needs --to" in capsys.readouterr().err
