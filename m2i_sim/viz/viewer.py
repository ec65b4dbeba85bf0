"""Open a recording in the rerun viewer, native or in the browser.

The viewer is the `rerun` binary that ships in the rerun-sdk wheel (`RERUN_CLI_PATH` overrides it, as
in `python -m rerun_cli`); it is started directly, not through `rerun_cli`'s Python wrapper, so that
it is this process's own child. Every server it starts binds to 127.0.0.1 only (`--bind`; rerun
0.41's default is 0.0.0.0): the native viewer's gRPC port, and with `web=True` the web viewer's HTTP
port and the gRPC port the page reads the recording from. To watch from another machine, forward
both ports, e.g. `ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST`.

Tested with rerun-sdk 0.41 to 0.47 (`TESTED_RERUN`). The web viewer's own address opens its welcome
page; the address that opens the recording names the gRPC server in its `url` query parameter,
`rerun+http://127.0.0.1:PORT/proxy` (0.47 calls the path `/relay` and still accepts `/proxy`), which
`web_viewer_url` builds.

Before anything starts, `check_recording`, `check_display` and `check_port_free` turn the failures
rerun reports badly (an empty viewer for a file that is not an rrd, a raw windowing-system error
without a display, a bind error deep in its log) into one line each. On Linux the viewer gets
SIGTERM when this process dies, however it dies (`PR_SET_PDEATHSIG`); elsewhere it is stopped when
`view` returns or is interrupted.
"""

from __future__ import annotations

import ctypes
import errno
import os
import signal
import socket
import subprocess
import sys
import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import quote

from m2i_sim.errors import FormatError, ViewerError

BIND = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876  # rerun's default
DEFAULT_WEB_PORT = 9090  # rerun's default
TESTED_RERUN = ((0, 41), (0, 47))  # (major, minor) of the oldest and newest rerun-sdk the tests have run on
RRD_MAGIC = b"RRF"  # an .rrd stream starts with a FourCC "RRF<n>" (0.41 - 0.47: "RRF2")
PR_SET_PDEATHSIG = 1  # linux/prctl.h


# ------------------------------------------------------------------------------------------ addresses
def recording_url(grpc_port: int) -> str:
    """The gRPC address the viewer serves the recording on."""
    return f"rerun+http://{BIND}:{grpc_port}/proxy"


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The address that opens the recording in a browser (the web viewer's own address shows its
    welcome page): the recording's gRPC address, percent-encoded, in the `url` parameter."""
    return f"http://{BIND}:{web_port}/?url={quote(recording_url(grpc_port), safe='')}"


def rerun_version() -> tuple[int, int]:
    """(major, minor) of the installed rerun-sdk."""
    import rerun

    major, minor = rerun.__version__.split(".")[:2]
    return int(major), int(minor)


def untested_version_note(version: tuple[int, int]) -> str | None:
    """A one-line warning when `version` lies outside `TESTED_RERUN`, else None."""
    low, high = TESTED_RERUN
    if low <= version <= high:
        return None
    return (f"rerun-sdk {version[0]}.{version[1]} is outside the versions m2i_sim is tested with "
            f"({low[0]}.{low[1]} to {high[0]}.{high[1]}); the viewer may not work")


def rerun_binary() -> Path:
    """The rerun viewer binary: `RERUN_CLI_PATH`, else the one in the rerun-sdk wheel."""
    if "RERUN_CLI_PATH" in os.environ:
        path = Path(os.environ["RERUN_CLI_PATH"])
    else:
        import rerun_cli

        folder = Path(rerun_cli.__file__).parent
        bundle = folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun"
        path = bundle if sys.platform == "darwin" and bundle.exists() else folder / "rerun"
    if sys.platform.startswith("win") and path.suffix != ".exe":
        path = path.with_name(path.name + ".exe")
    if not path.is_file():
        raise ViewerError(f"no rerun viewer binary at {path} (reinstall rerun-sdk, or set RERUN_CLI_PATH)")
    return path


# ------------------------------------------------------------------------------------------ checks
def check_recording(path: str | Path) -> Path:
    """`path` if it is a readable .rrd with a recording in it; else a clear error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such recording")
    with open(path, "rb") as handle:
        head = handle.read(4)
    if len(head) < 4 or not head.startswith(RRD_MAGIC):
        raise FormatError(f"{path}: not a rerun recording (an .rrd starts with 'RRF', this file with {head!r}); "
                          "write one with `m2i-sim rollout --rrd` or `m2i-sim sweep`")
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a file without footer (truncated, older rerun) is scanned whole
            stores = RrdReader(path).recordings()
    except Exception as error:  # rerun raises RuntimeError (0.47) or its own types (0.41)
        raise FormatError(f"{path}: a damaged rerun recording: {error}") from error
    if not stores:
        raise FormatError(f"{path}: the .rrd holds no recording (only a blueprint, or nothing)")
    return path


def check_display(environ: Mapping[str, str] | None = None, platform: str | None = None) -> None:
    """On Linux and the other X11 / Wayland systems, a display to open the native viewer's window on
    (`environ` and `platform` default to this process's)."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform in ("darwin", "win32", "cygwin") or environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return
    raise ViewerError("no display (neither DISPLAY nor WAYLAND_DISPLAY is set), so the native viewer cannot "
                      "open a window; use `m2i-sim view FILE --web` and open the address it prints in a browser")


def check_port(port: int, option: str) -> None:
    """A port number the viewer can bind; `option` is the command-line flag that sets it."""
    if not 1 <= port <= 65535:
        raise ViewerError(f"{option} {port}: not a port number (1-65535)")


def check_port_free(port: int, option: str) -> None:
    """Nothing listens on 127.0.0.1:`port`; else an error naming the port and the option that changes it."""
    check_port(port, option)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # like rerun: a TIME_WAIT port is free
        try:
            probe.bind((BIND, port))
        except OSError as error:
            taken = error.errno == errno.EADDRINUSE
            raise ViewerError(f"port {port} on {BIND} is {'already in use' if taken else f'not usable ({error})'}"
                              f"; pick another with {option} PORT") from error


# ------------------------------------------------------------------------------------------ the process
def viewer_command(path: str | Path, *, web: bool = False, port: int | None = None, web_port: int | None = None,
                   extra: list[str] | None = None) -> list[str]:
    """The command line that opens `path`; `port` is the gRPC port, `web_port` the web viewer's HTTP
    port (with `web`); `extra` is passed on to rerun as is (e.g. `--screenshot-to`)."""
    command = [str(rerun_binary()), str(path), "--bind", BIND]
    if web:
        command += ["--web-viewer", "--port", str(DEFAULT_GRPC_PORT if port is None else port),
                    "--web-viewer-port", str(DEFAULT_WEB_PORT if web_port is None else web_port)]
    elif port is not None:
        command += ["--port", str(port)]
    return command + list(extra or [])


def _die_with_parent(libc: ctypes.CDLL, parent_pid: int) -> None:
    """In the forked child before exec (Linux): ask for SIGTERM when the parent dies; if it already
    has, go now."""
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)


def start_viewer(command: list[str], **popen: object) -> subprocess.Popen:
    """Start the viewer as a child that ends when this process ends (on Linux, even on SIGKILL)."""
    if sys.platform.startswith("linux"):
        libc, parent = ctypes.CDLL(None, use_errno=True), os.getpid()  # loaded here: the child only calls it
        popen["preexec_fn"] = lambda: _die_with_parent(libc, parent)
    return subprocess.Popen(command, **popen)  # type: ignore[call-overload]


def stop_viewer(process: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after `timeout_s`."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _raise_exit(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def view(path: str | Path, *, web: bool = False, port: int | None = None, web_port: int | None = None) -> int:
    """Check, then open a recording and wait until the viewer (or, with `web`, the server) ends; its
    exit status. With `web` it prints the address that opens the recording first."""
    path = check_recording(path)
    grpc_port = DEFAULT_GRPC_PORT if port is None else port
    http_port = DEFAULT_WEB_PORT if web_port is None else web_port
    if not web:
        check_display()
    check_port_free(grpc_port, "--port")
    if web:
        check_port_free(http_port, "--web-port")
    note = untested_version_note(rerun_version())
    if note:
        print(f"m2i-sim: warning: {note}", file=sys.stderr)
    command = viewer_command(path, web=web, port=grpc_port, web_port=http_port)
    if web:
        print(f"open {web_viewer_url(http_port, grpc_port)}\n"
              f"(the web viewer of {path} on {BIND} only: page on port {http_port} (--web-port), recording "
              f"over gRPC on port {grpc_port} (--port); Ctrl-C stops it)", flush=True)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_exit) if main_thread else None
    process = start_viewer(command)
    try:
        return process.wait()
    except KeyboardInterrupt:
        return 130
    finally:
        stop_viewer(process)
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
