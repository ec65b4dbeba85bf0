"""The address `m2i-sim view --web` prints serves the recording: rerun's own client receives it over
that gRPC address, and a real browser (headless Chromium, software WebGL) draws the recorded scene.

The browser test needs Debian's `chromium` (`.ci/run` installs it) and is skipped without it. It
drives Chromium over the DevTools protocol on a pipe (`--remote-debugging-pipe`: NUL-separated JSON
on file descriptors 3 and 4, no extra package) and takes screenshots until the scene appears: a
single `--screenshot` comes out blank, because the viewer is still loading when it is taken.
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.viz.recording import INFLUENCER_COLOUR, write_recording
from m2i_sim.viz.viewer import recording_url, rerun_binary, web_viewer_url
from test_viewer import _wait_for_listeners, free_port, isolated_env

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_WAIT_S = 90.0  # llvmpipe / SwiftShader on two busy cores: the scene appears after ~30 s


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory) -> Path:
    scene = load_spec(SCENARIOS / "unprotected_left.toml")
    result = rollout(scene, make_policies(scene, PolicyKind.CV), RolloutConfig(horizon_steps=20))
    return write_recording(tmp_path_factory.mktemp("rrd") / "left.rrd", scene.context.road, {"cv": result})


@pytest.fixture()
def web_view(tmp_path, recording_file):
    """`m2i-sim view --web` running on free ports: (process, ports, the address it printed)."""
    port, web_port = free_port(), free_port()
    process = subprocess.Popen([sys.executable, "-c", "import sys; from m2i_sim.cli import main; sys.exit(main())",
                                "view", str(recording_file), "--web", "--port", str(port), "--web-port", str(web_port)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=isolated_env(tmp_path))
    try:
        _wait_for_listeners(process, {port, web_port})
        printed = process.stdout.readline().strip().removeprefix("open ")
        yield process, (port, web_port), printed
    finally:
        process.terminate()
        process.wait(timeout=10)


@pytest.mark.slow
def test_rerun_receives_the_recording_over_the_printed_grpc_address(tmp_path, web_view):
    _, (port, web_port), printed = web_view
    assert printed == web_viewer_url(web_port, port)
    receive = [str(rerun_binary()), "--port", str(free_port()), "--test-receive"]  # its own server on a free port
    env = {k: v for k, v in isolated_env(tmp_path).items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([*receive, recording_url(port)], capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    wrong = subprocess.run([*receive, recording_url(free_port())], capture_output=True, text=True, timeout=60, env=env)
    assert wrong.returncode != 0  # the check can fail: nothing is served on another port


class DevTools:
    """Chromium's DevTools protocol over `--remote-debugging-pipe`: commands on fd 3, replies on fd 4."""

    def __init__(self, command: list[str], log: Path) -> None:
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def map_fds() -> None:  # in the child: the two pipe ends onto fds 3 and 4, wherever they were
            high = [fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (to_chrome_r, from_chrome_w)]
            os.dup2(high[0], 3)
            os.dup2(high[1], 4)

        with open(log, "w") as err:
            self.process = subprocess.Popen(command, preexec_fn=map_fds, close_fds=False, stdout=subprocess.DEVNULL,
                                            stderr=err, start_new_session=True)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buffer, self._id = b"", 0

    def call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params or {}, **({"sessionId": session} if session else {})}
        os.write(self._to_chrome, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                data = os.read(self._from_chrome, 1 << 20)
                if not data:
                    raise AssertionError(f"chromium closed its DevTools pipe (exit {self.process.poll()})")
                self._buffer += data
            raw, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                assert "error" not in reply, reply
                return reply["result"]

    def close(self) -> None:
        try:
            os.killpg(self.process.pid, 15)
        except ProcessLookupError:
            pass
        self.process.wait(timeout=10)
        os.close(self._to_chrome)
        os.close(self._from_chrome)


def _influencer_pixels(png: bytes) -> int:
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)  # (H, W, 3)
    return int((np.abs(image - np.array(INFLUENCER_COLOUR)).max(axis=-1) <= 12).sum())


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install chromium)")
def test_the_printed_address_shows_the_recording_in_a_browser(tmp_path, web_view):
    _, _, printed = web_view
    browser = DevTools([CHROMIUM, "--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
                        "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-dev-shm-usage",
                        f"--user-data-dir={tmp_path / 'chromium'}", "--window-size=1024,700",
                        "--remote-debugging-pipe", printed], tmp_path / "chromium.log")
    try:
        page = next(t for t in browser.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        session = browser.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        deadline, pixels, shot = time.monotonic() + BROWSER_WAIT_S, 0, b""
        while pixels <= 200 and time.monotonic() < deadline:
            time.sleep(3.0)
            shot = base64.b64decode(browser.call("Page.captureScreenshot", {"format": "png"}, session)["data"])
            pixels = _influencer_pixels(shot)
        (tmp_path / "browser.png").write_bytes(shot)
        assert pixels > 200, (f"the influencer is not drawn after {BROWSER_WAIT_S:.0f} s ({pixels} pixels of its "
                              f"colour); see {tmp_path / 'browser.png'}")
    finally:
        browser.close()
