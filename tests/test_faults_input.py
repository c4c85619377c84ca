"""Bad values on the command line that crashed or hung: a --db symlink loop, a read-only SQLite URL the store would
have written anyway, a --host no server can bind (it hung after a warning), and the URL printed for an IPv6
wildcard. Each is one line naming the flag, at once."""

import time

import pytest

from app.ui.access import browser_host, check_host
from tests.test_faults import run_cli


@pytest.fixture
def loop(tmp_path):
    a, b = tmp_path / "loopA", tmp_path / "loopB"
    a.symlink_to(b)
    b.symlink_to(a)
    return a


@pytest.mark.parametrize("argv", [["status"], ["init"], ["review", "--auto"], ["round", "start"]])
def test_a_db_symlink_loop_is_one_line(loop, capsys, argv):
    rc, err = run_cli([*argv, "--db", str(loop)], capsys)
    assert rc == 1 and len(err) == 1 and "cannot be resolved" in err[0] and str(loop) in err[0], err


def test_a_read_only_sqlite_url_is_refused_and_nothing_is_written(tmp_path, capsys):
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = db.stat().st_mtime_ns, db.stat().st_size
    rc, err = run_cli(["status", "--db", f"sqlite:///{db}?mode=ro"], capsys)
    assert rc == 1 and len(err) == 1 and "mode=ro" in err[0], err
    assert (db.stat().st_mtime_ns, db.stat().st_size) == before


@pytest.mark.parametrize("host", ["999.1.1.1", "not a host", "a..b", "x-"])
def test_a_host_no_server_can_bind_is_one_line_at_once(tmp_path, capsys, host):
    for argv in (["serve", "--db", str(tmp_path / "m.db")], ["play", str(tmp_path)]):
        t0 = time.perf_counter()
        rc, err = run_cli([*argv, "--host", host], capsys)
        assert rc != 0 and err and "--host" in err[-1] and host in err[-1], err
        assert time.perf_counter() - t0 < 5.0


def test_hosts_that_bind_pass_and_urls_a_browser_can_open():
    for host in ("127.0.0.1", "0.0.0.0", "::", "::1", "localhost"):
        assert check_host(host) == host
    assert browser_host("::") == "[::1]" and browser_host("0.0.0.0") == "127.0.0.1"
    assert browser_host("::1") == "[::1]" and browser_host("10.1.2.3") == "10.1.2.3"
