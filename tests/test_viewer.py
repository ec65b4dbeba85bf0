"""`m2i-sim view`: the address it prints, the checks it makes before starting rerun (the file, the
display, the ports), the rerun versions it declares, and a viewer that ends with its parent."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
import psutil
import pytest
import rerun as rr
import rerun.blueprint as rrb

from m2i_sim.cli import main
from m2i_sim.errors import FormatError, ViewerError
from m2i_sim.viz import viewer
from m2i_sim.viz.viewer import (BIND, TESTED_RERUN, check_display, check_port_free, check_recording,
                                recording_url, untested_version_note, web_viewer_url)

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind((BIND, 0))
        return s.getsockname()[1]


def isolated_env(tmp_path: Path) -> dict[str, str]:
    """The viewer keeps state and analytics settings under HOME: give it a throwaway one."""
    runtime = tmp_path / "xdg-runtime"
    runtime.mkdir(mode=0o700, exist_ok=True)
    return {**os.environ, "HOME": str(tmp_path), "XDG_RUNTIME_DIR": str(runtime)}


@pytest.fixture(scope="module")
def tiny_rrd(tmp_path_factory) -> Path:
    """A small real recording: three points on a `step` timeline."""
    path = tmp_path_factory.mktemp("rrd") / "tiny.rrd"
    rec = rr.RecordingStream("m2i_sim_test", recording_id="tiny", send_properties=False)
    rec.save(str(path))
    for step in range(3):
        rec.set_time("step", sequence=step)
        rec.log("world/points", rr.Points2D(np.array([[0.0, 0.0], [1.0, step]])))
    rec.flush()
    rec.disconnect()
    return path


def test_the_printed_address_opens_the_recording_on_localhost():
    url = urlsplit(web_viewer_url(9191, 9292))
    assert (url.scheme, url.hostname, url.port) == ("http", BIND, 9191)
    assert parse_qs(url.query) == {"url": [recording_url(9292)]}
    assert "+" not in url.query  # a bare "+" would reach the page as a space
    grpc = urlsplit(recording_url(9292))
    assert (grpc.scheme, grpc.hostname, grpc.port, grpc.path) == ("rerun+http", BIND, 9292, "/proxy")


def test_the_declared_rerun_range_is_the_tested_one():
    spec = next(d for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
                if d.startswith("rerun-sdk"))
    low, high = TESTED_RERUN
    assert spec == f"rerun-sdk>={low[0]}.{low[1]},<{high[0]}.{high[1] + 1}"
    assert untested_version_note(viewer.rerun_version()) is None  # the installed rerun is in range
    assert untested_version_note(low) is None and untested_version_note(high) is None
    note = untested_version_note((high[0], high[1] + 1))
    assert note is not None and f"{low[0]}.{low[1]} to {high[0]}.{high[1]}" in note
    assert untested_version_note((low[0], low[1] - 1)) is not None


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_check_recording_accepts_an_rrd_and_names_what_is_wrong_with_other_files(tmp_path, tiny_rrd):
    assert check_recording(tiny_rrd) == tiny_rrd
    real = tiny_rrd.read_bytes()
    cases = {"text": (b"step,x,y\n0,1,2\n", "not a rerun recording"), "empty": (b"", "not a rerun recording"),
             "garbage": (real[:12] + bytes(range(256)) * 8, "damaged rerun recording")}
    for name, (data, message) in cases.items():
        path = _write(tmp_path / f"{name}.rrd", data)
        with pytest.raises(FormatError, match=re.escape(str(path)) + ".*" + message):
            check_recording(path)
    blueprint_only = tmp_path / "blueprint.rrd"
    rrb.Blueprint(rrb.Spatial2DView(origin="world")).save("m2i_sim_test", str(blueprint_only))
    with pytest.raises(FormatError, match="holds no recording"):
        check_recording(blueprint_only)
    with pytest.raises(FormatError, match="no such recording"):
        check_recording(tmp_path / "missing.rrd")


def test_view_refuses_a_plain_text_rrd_briefly(tmp_path, capsys):
    path = _write(tmp_path / "notes.rrd", b"hello\n")
    assert main(["view", str(path), "--web"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("m2i-sim: error: ") and "notes.rrd: not a rerun recording" in err and err.count("\n") == 1


def test_no_display_says_so_and_suggests_web(tiny_rrd, monkeypatch, capsys):
    with pytest.raises(ViewerError, match="no display.*--web"):
        check_display({}, platform="linux")
    check_display({"DISPLAY": ":0"}, platform="linux")
    check_display({"WAYLAND_DISPLAY": "wayland-0"}, platform="linux")
    check_display({}, platform="darwin")  # macOS and Windows always have one
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viewer, "start_viewer", lambda *a, **k: pytest.fail("the viewer was started"))
    if sys.platform.startswith("linux"):
        assert main(["view", str(tiny_rrd)]) == 2
        err = capsys.readouterr().err
        assert "no display" in err and "m2i-sim view FILE --web" in err


@pytest.mark.parametrize("option", ["--port", "--web-port"])
def test_a_port_in_use_names_the_port_and_its_option(tiny_rrd, monkeypatch, capsys, option):
    monkeypatch.setattr(viewer, "start_viewer", lambda *a, **k: pytest.fail("the viewer was started"))
    with socket.socket() as taken:
        taken.bind((BIND, 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ViewerError, match=f"port {port} .*already in use.*{option} PORT"):
            check_port_free(port, option)
        other = "--web-port" if option == "--port" else "--port"
        assert main(["view", str(tiny_rrd), "--web", option, str(port), other, str(free_port())]) == 2
        assert f"port {port} on 127.0.0.1 is already in use; pick another with {option} PORT" in capsys.readouterr().err
    check_port_free(port, option)  # free again once closed
    with pytest.raises(ViewerError, match="--port 0: not a port number"):
        check_port_free(0, "--port")


def _wait_for_listeners(process: subprocess.Popen, ports: set[int], timeout_s: float = 30.0) -> list[psutil.Process]:
    """The process's descendants once they listen on all of `ports`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert process.poll() is None, f"m2i-sim view exited with {process.returncode}"
        children = psutil.Process(process.pid).children(recursive=True)
        listening = set()
        for child in children:
            try:
                listening |= {c.laddr.port for c in child.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
            except psutil.NoSuchProcess:
                pass
        if ports <= listening:
            return children
        time.sleep(0.2)
    raise AssertionError(f"the viewer did not listen on {sorted(ports)} within {timeout_s} s")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIGKILL clean-up relies on Linux's PR_SET_PDEATHSIG")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_killing_view_ends_the_viewer_and_frees_its_ports(tmp_path, tiny_rrd, sig):
    port, web_port = free_port(), free_port()
    process = subprocess.Popen([sys.executable, "-c", "import sys; from m2i_sim.cli import main; sys.exit(main())",
                                "view", str(tiny_rrd), "--web", "--port", str(port), "--web-port", str(web_port)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=isolated_env(tmp_path))
    children: list[psutil.Process] = []
    try:
        children = _wait_for_listeners(process, {port, web_port})
        assert process.stdout.readline().strip() == f"open {web_viewer_url(web_port, port)}"
        process.send_signal(sig)
        process.wait(timeout=10)
        gone, alive = psutil.wait_procs(children, timeout=5)
        assert not alive, f"still running after {sig.name} of m2i-sim view: {alive}"
        check_port_free(port, "--port")
        check_port_free(web_port, "--web-port")
    finally:
        for started in (psutil.Process(process.pid), *children) if process.poll() is None else children:
            try:
                started.kill()
            except psutil.NoSuchProcess:
                pass
        process.wait(timeout=10)
