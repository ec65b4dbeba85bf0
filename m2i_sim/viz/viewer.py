"""Open a recording in the rerun viewer, native or in the browser.

The viewer is the `rerun` binary that ships in the rerun-sdk wheel, run as `python -m rerun_cli`
(which honours `RERUN_CLI_PATH`). Every server it starts binds to 127.0.0.1 only (`--bind`; rerun's
own default is 0.0.0.0): the native viewer's gRPC port, and with `web=True` the web viewer's HTTP
port and the gRPC port the page reads the recording from. To watch from another machine, forward
both ports, e.g. `ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from m2i_sim.errors import M2ISimError

BIND = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876  # rerun's default
DEFAULT_WEB_PORT = 9090  # rerun's default


def viewer_command(path: str | Path, *, web: bool = False, port: int | None = None, web_port: int | None = None,
                   extra: list[str] | None = None) -> list[str]:
    """The command line that opens `path`; `port` is the gRPC port, `web_port` the web viewer's HTTP
    port (with `web`); `extra` is passed on to rerun as is (e.g. `--screenshot-to`)."""
    command = [sys.executable, "-m", "rerun_cli", str(path), "--bind", BIND]
    if web:
        command += ["--web-viewer", "--port", str(port or DEFAULT_GRPC_PORT),
                    "--web-viewer-port", str(web_port or DEFAULT_WEB_PORT)]
    elif port is not None:
        command += ["--port", str(port)]
    return command + list(extra or [])


def view(path: str | Path, *, web: bool = False, port: int | None = None, web_port: int | None = None) -> int:
    """Open a recording and wait until the viewer (or, with `web`, the server) ends; its exit status."""
    path = Path(path)
    if not path.is_file():
        raise M2ISimError(f"{path}: no such recording")
    if web:
        print(f"serving the web viewer on http://{BIND}:{web_port or DEFAULT_WEB_PORT} (this machine only; "
              f"gRPC on {BIND}:{port or DEFAULT_GRPC_PORT}); Ctrl-C stops it", flush=True)
    try:
        return subprocess.call(viewer_command(path, web=web, port=port, web_port=web_port))
    except KeyboardInterrupt:
        return 130
