"""`hmw view`: a finished flight's recording in the Rerun viewer, native or in a browser.

Everything listens on 127.0.0.1 only. The native viewer needs a display; without one
(``DISPLAY`` and ``WAYLAND_DISPLAY`` unset) `hmw view` says so and points to ``--web``,
which serves the web viewer and the recording (`rerun --serve-web`) and prints the URL to
open, with ``renderer=webgl`` (the WebGPU renderer crashes in headless Chromium).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

from link.errors import HmwError
from link.runtime.rt import die_with_parent

HOST = "127.0.0.1"


def rerun_exe() -> str:
    """The viewer binary itself (rerun-sdk's rerun_cli), not the Python wrapper script in
    bin/, which runs it as a child: stopping the wrapper would leave the server running."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else "rerun"


def recording_of(path: Path) -> Path:
    rrd = path / "flight.rrd" if path.is_dir() else path
    if not rrd.is_file():
        raise HmwError(f"DIR: no recording at {rrd}")
    return rrd


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def has_display() -> bool:
    return sys.platform != "linux" or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def web_url(web_port: int, grpc_port: int, renderer: str = "webgl") -> str:
    proxy = quote(f"rerun+http://{HOST}:{grpc_port}/proxy", safe="")
    return f"http://{HOST}:{web_port}/?url={proxy}&renderer={renderer}"


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise HmwError(f"the Rerun viewer exited with {proc.returncode} before serving")
        try:
            with socket.create_connection((HOST, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise HmwError(f"the Rerun viewer did not listen on {HOST}:{port} within {timeout_s:g} s")


def serve_web(rrd: Path, web_port: int = 0, grpc_port: int = 0, log=subprocess.DEVNULL,
              timeout_s: float = 30.0) -> tuple[subprocess.Popen, str]:
    """Start `rerun --serve-web` on the recording (127.0.0.1 only); (process, URL to open)
    once its web server answers."""
    web_port = web_port or free_port()
    grpc_port = grpc_port or free_port()
    proc = subprocess.Popen(
        [
            rerun_exe(),
            "--serve-web",
            str(rrd),
            "--bind",
            HOST,
            "--web-viewer-port",
            str(web_port),
            "--port",
            str(grpc_port),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env={**os.environ, "CI": os.environ.get("CI", "1")},
        preexec_fn=die_with_parent,
    )
    try:
        _wait_listening(web_port, proc, timeout_s)
        _wait_listening(grpc_port, proc, timeout_s)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, web_url(web_port, grpc_port)


NO_DISPLAY = "no display here (DISPLAY and WAYLAND_DISPLAY are unset), so no native viewer"
HEADLESS_ENV = "HMW_VIEWER_HEADLESS"   # tests: `--rerun spawn` starts the gRPC server without the window


def viewer_command(port: int, headless: bool = False) -> list[str]:
    """The live viewer `hmw run --rerun spawn` starts: the venv's rerun (``rerun_exe``, not
    whatever is on PATH), its gRPC server on 127.0.0.1 only (rerun's own spawn binds 0.0.0.0)."""
    return [
        rerun_exe(),
        "--serve-grpc" if headless else "--hide-welcome-screen",
        "--bind",
        HOST,
        "--port",
        str(port),
    ]


def spawn_viewer(log_path: Path, timeout_s: float = 30.0) -> tuple[int, str]:
    """Start the live viewer in a session of its own (it stays open when the flight ends,
    until the user closes it); (pid, the gRPC URL to stream to) once it listens."""
    port = free_port()
    log = open(log_path, "w")
    proc = subprocess.Popen(viewer_command(port, bool(os.environ.get(HEADLESS_ENV))), stdout=log,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "CI": os.environ.get("CI", "1")})
    log.close()
    try:
        _wait_listening(port, proc, timeout_s)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc.pid, f"rerun+http://{HOST}:{port}/proxy"


def view(path: Path, web: bool, web_port: int = 0) -> int:
    rrd = recording_of(path)
    if not web:
        if not has_display():
            raise HmwError(
                f"{NO_DISPLAY}: serve the web viewer with `hmw view {path} --web` and open the URL it prints"
            )
        rc = subprocess.call([rerun_exe(), str(rrd), "--bind", HOST])
        if rc != 0:
            print(f"hmw view: the Rerun viewer exited with {rc}; without a working display use "
                  f"`hmw view {path} --web`", file=sys.stderr)
        return rc
    proc, url = serve_web(rrd, web_port)
    print(f"hmw view: serving {rrd} on 127.0.0.1; open {url}  (Ctrl-C to stop)", flush=True)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()
        return 0
