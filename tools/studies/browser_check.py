"""The recording in a real browser: serve a flight's recording with the Rerun web viewer
(tools.system.viewer, 127.0.0.1 only), load it in headless Chromium (Debian's ``chromium``), and
check that the viewer runs the recording's blueprint, with every view of
tools.system.recorder.blueprint(); a screenshot of the page shows what a user sees.

`python -m tools.studies.browser_check DIR [--screenshot FILE]` (tests/test_recording.py runs it on
a short flight when /usr/bin/chromium exists). Chromium is driven over the DevTools protocol
on a pipe (``--remote-debugging-pipe``: no port, no extra dependency). The active blueprint
is read back from the page (the viewer's ``save_blueprint()``, an RRD) and decoded with
rerun-sdk. The WebGPU renderer crashes in headless Chromium; ``renderer=webgl`` works.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from link.errors import HmwError
from tools.system.viewer import recording_of, serve_web

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-extensions", "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
                  "--remote-debugging-pipe")
WINDOW = (1600, 1000)

# the page's active blueprint, base64 (null until the viewer runs and has one)
_BLUEPRINT_JS = """(() => {
  const h = window._handle;
  if (!h) return null;
  if (h.has_panicked()) return "PANIC:" + h.panic_message();
  let bytes;
  try { bytes = h.save_blueprint(); } catch (e) { return null; }
  let s = "";
  for (let i = 0; i < bytes.length; i += 8192)
    s += String.fromCharCode.apply(null, bytes.subarray(i, i + 8192));
  return btoa(s);
})()"""


class Chromium:
    """Headless Chromium and a DevTools session on one page, over --remote-debugging-pipe
    (the browser reads NUL-terminated JSON on its fd 3 and writes on its fd 4)."""

    def __init__(self, exe: str = CHROMIUM):
        self.profile = tempfile.mkdtemp(prefix="hmw-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def fds():                  # copies first: either pipe end may itself be fd 3 or 4
            a, b = os.dup(to_browser_r), os.dup(from_browser_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [
                exe,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={self.profile}",
                f"--window-size={WINDOW[0]},{WINDOW[1]}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=fds,
            pass_fds=(3, 4),
        )
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf = b""
        self._id = 0
        self.session = None

    def call(
        self, method: str, params: dict | None = None, session: bool = True, timeout_s: float = 120.0
    ) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise HmwError(f"chromium: {method}: {reply['error'].get('message')}")
                    return reply.get("result", {})
            chunk = os.read(self._from_browser, 1 << 16)
            if not chunk:
                raise HmwError(f"chromium exited (code {self.proc.poll()}) during {method}")
            self._buf += chunk
        raise HmwError(f"chromium: no answer to {method} in {timeout_s:g} s")

    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", {"url": url}, session=False)["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True},
                                 session=False)["sessionId"]

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return r.get("result", {}).get("value")

    def screenshot(self, path: Path) -> None:
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        try:
            os.close(self._to_browser)
            os.close(self._from_browser)
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)


def blueprint_views(rrd_bytes: bytes) -> list[str]:
    """The display names of the views in a blueprint RRD (as the viewer saved it)."""
    import rerun as rr

    with tempfile.NamedTemporaryFile(suffix=".rbl") as f:
        f.write(rrd_bytes)
        f.flush()
        reader = rr.chunk.RrdReader(f.name)
        names = []
        for store in reader.blueprints():
            for chunk in reader.stream(store=store):
                batch = chunk.to_record_batch()
                if "ViewBlueprint:display_name" in batch.schema.names:
                    names += [v for row in batch.column("ViewBlueprint:display_name").to_pylist()
                              for v in (row or []) if v]
        return names


def check(path: Path, screenshot: Path | None = None, timeout_s: float = 90.0) -> dict:
    """Serve, load, check; {'views': [...], 'seconds': load time, 'screenshot': path}."""
    from tools.system.recorder import blueprint

    if not Path(CHROMIUM).exists():
        raise HmwError(f"{CHROMIUM} is missing: apt-get install chromium")
    rrd = recording_of(path)
    want = [v.name for v in _views(blueprint())]
    server, url = serve_web(rrd)
    browser = Chromium()
    try:
        t0 = time.monotonic()
        browser.open(url)
        views: list[str] = []
        while time.monotonic() - t0 < timeout_s:
            value = browser.evaluate(_BLUEPRINT_JS)
            if isinstance(value, str) and value.startswith("PANIC:"):
                raise HmwError(f"the web viewer crashed: {value[6:]}")
            if value:
                views = blueprint_views(base64.b64decode(value))
                if set(want) <= set(views):
                    break
            time.sleep(0.5)
        else:
            raise HmwError(f"the web viewer did not show the blueprint's views within {timeout_s:g} s "
                           f"(it has {sorted(set(views))})")
        seconds = time.monotonic() - t0
        time.sleep(2.0)                       # let the plots draw before the picture
        if screenshot is not None:
            browser.screenshot(screenshot)
        return {
            "views": views,
            "seconds": round(seconds, 2),
            "screenshot": str(screenshot) if screenshot else None,
        }
    finally:
        browser.close()
        server.terminate()
        server.wait()


def _views(bp) -> list:
    """The views of a blueprint's layout, depth first."""
    out, todo = [], [bp.root_container]
    while todo:
        item = todo.pop(0)
        if hasattr(item, "contents") and not hasattr(item, "origin"):
            todo = list(item.contents) + todo
        else:
            out.append(item)
    return out


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m tools.studies.browser_check", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("dir", type=Path, metavar="DIR")
    p.add_argument("--screenshot", type=Path, default=None, metavar="FILE")
    a = p.parse_args(argv)
    try:
        r = check(a.dir, a.screenshot)
    except HmwError as exc:
        print(f"browser check: error: {exc}")
        return 2
    print(f"browser check: {len(set(r['views']))} views of the blueprint shown after {r['seconds']} s"
          + (f"; screenshot {r['screenshot']}" if r["screenshot"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
