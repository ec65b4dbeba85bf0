"""The real rerun viewer: a screenshot of a recording rendered under Xvfb (software Vulkan) shows
the recorded scene, and `m2i-sim view --web` serves on 127.0.0.1 only.

The screenshot needs Debian's xvfb and mesa-vulkan-drivers (`.ci/run` installs them); it is
skipped only when `xvfb-run` is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest
from PIL import Image

from m2i_sim.sim.rollout import rollout
from m2i_sim.sim.scene import PolicyKind
from m2i_sim.sim.scene_policies import make_policies
from m2i_sim.sim.spec import load_spec
from m2i_sim.sim.types import RolloutConfig
from m2i_sim.viz.recording import INFLUENCER_COLOUR, write_recording
from m2i_sim.viz.viewer import BIND, viewer_command
from test_viewer import free_port as _free_port, isolated_env as _isolated_env

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
WINDOW = "640x450"  # logical points; Xvfb's DPI makes it 1280x900 pixels. Larger windows render slowly on llvmpipe.


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory) -> Path:
    scene = load_spec(SCENARIOS / "unprotected_left.toml")
    result = rollout(scene, make_policies(scene, PolicyKind.CV), RolloutConfig(horizon_steps=20))
    return write_recording(tmp_path_factory.mktemp("rrd") / "left.rrd", scene.context.road, {"cv": result})


@pytest.mark.skipif(shutil.which("xvfb-run") is None,
                    reason="xvfb-run is not installed (Debian: apt-get install xvfb xauth mesa-vulkan-drivers)")
def test_viewer_screenshot_shows_the_scene(tmp_path, recording_file):
    shot = tmp_path / "shot.png"
    command = ["xvfb-run", "-a", *viewer_command(recording_file, port=_free_port(), extra=[
        "--renderer", "vulkan", "--window-size", WINDOW, "--screenshot-to", str(shot)])]
    done = subprocess.run(command, check=False, capture_output=True, text=True, timeout=120, env=_isolated_env(tmp_path))
    assert done.returncode == 0 and shot.is_file(), f"rerun failed ({done.returncode}):\n{done.stderr[-3000:]}"
    image = np.asarray(Image.open(shot).convert("RGB")).astype(np.int16)  # (H, W, 3)
    assert image.shape[0] >= 400 and image.shape[1] >= 600, image.shape
    assert image.std() > 15.0, "the screenshot is (nearly) one colour"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 500, "the screenshot has too few colours"
    influencer = (np.abs(image - np.array(INFLUENCER_COLOUR)).max(axis=-1) <= 12).sum()
    assert influencer > 200, f"the influencer (plan, path, footprint) is not drawn: {influencer} pixels of its colour"


def test_web_viewer_listens_on_localhost_only(tmp_path, recording_file):
    port, web_port = _free_port(), _free_port()
    process = subprocess.Popen(viewer_command(recording_file, web=True, port=port, web_port=web_port),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_isolated_env(tmp_path),
                               start_new_session=True)
    try:
        deadline, status = time.monotonic() + 30, None
        while status is None and time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://{BIND}:{web_port}/", timeout=2) as response:
                    status = response.status
            except OSError:
                assert process.poll() is None, f"the viewer exited with {process.returncode}"
                time.sleep(0.2)
        assert status == 200
        listening = set()
        for p in [psutil.Process(process.pid), *psutil.Process(process.pid).children(recursive=True)]:
            try:  # the viewer's short-lived helper processes may be gone already
                listening |= {(c.laddr.ip, c.laddr.port) for c in p.net_connections(kind="inet")
                              if c.status == psutil.CONN_LISTEN}
            except psutil.NoSuchProcess:
                continue
        assert {(BIND, port), (BIND, web_port)} <= listening
        assert {ip for ip, _ in listening} == {BIND}, listening
    finally:
        os.killpg(process.pid, 15)
        process.wait(timeout=10)
