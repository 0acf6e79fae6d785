"""Screenshots of rerun's web viewer in a headless Chromium (the `viz` extra plus a `chromium`
binary, e.g. Debian's `apt install chromium`): what a viewer recording looks like, without a
display or a GPU (WebGL through SwiftShader, Chromium's software rasteriser).

    python benchmarks/viewer_screenshot.py RECORDING.rrd OUT.png [--wait 60]
    python benchmarks/viewer_screenshot.py --datagen OUT.png      # generates a small procedural
                                                                  # dataset and shows it (minutes)

`screenshot(url, ...)` drives Chromium through its DevTools protocol over a pipe (stdlib only:
no websocket client, no playwright); `serve_recording(rrd)` serves a recording with the
`rerun --web-viewer` CLI. tests/test_viewer_web.py uses both.
"""
from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_url(web_port: int, grpc_port: int) -> str:
    return f"http://localhost:{web_port}/?url={quote(f'rerun+http://localhost:{grpc_port}/proxy', safe='')}"


class Chromium:
    """A headless Chromium driven over --remote-debugging-pipe (fd 3: commands in, fd 4: replies)."""

    def __init__(self, exe: str, size=(1400, 900), profile: str | None = None) -> None:
        self._profile = tempfile.mkdtemp(prefix="chromium-profile-") if profile is None else profile
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def fds():  # in the child: the two pipe ends at fds 3 and 4, whatever numbers they had
            a = fcntl.fcntl(to_chrome_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_chrome_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        args = [exe, "--headless=new", "--no-sandbox", "--remote-debugging-pipe", "--no-first-run",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",  # WebGL without a GPU
                f"--window-size={size[0]},{size[1]}", f"--user-data-dir={self._profile}", "about:blank"]
        self.proc = subprocess.Popen(args, pass_fds=(3, 4), preexec_fn=fds, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf, self._id = b"", 0

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buf += chunk
            raw, _, self._buf = self._buf.partition(b"\0")
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def open(self, url: str) -> str:
        target = self.send("Target.createTarget", {"url": url})["targetId"]
        return self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def capture(self, session: str) -> bytes:
        return base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"}, session)["data"])

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        os.close(self._w)
        os.close(self._r)
        shutil.rmtree(self._profile, ignore_errors=True)


def screenshot(url: str, out: Path, wait_s: float = 60.0, done=None, every_s: float = 5.0, size=(1400, 900),
               exe: str | None = None) -> bytes:
    """PNG of `url` in headless Chromium after `wait_s` seconds, or as soon as `done(png_bytes)`
    says the page shows what it should (checked every `every_s` seconds). Written to `out`."""
    exe = exe or find_chromium()
    if exe is None:
        raise RuntimeError(f"no Chromium found (tried {', '.join(CHROMIUM_NAMES)}); e.g. apt install chromium")
    browser = Chromium(exe, size)
    try:
        session = browser.open(url)
        t_end = time.monotonic() + wait_s
        while True:
            time.sleep(every_s)
            png = browser.capture(session)
            if (done is not None and done(png)) or time.monotonic() >= t_end:
                break
    finally:
        browser.close()
    Path(out).write_bytes(png)
    return png


def rerun_binary() -> str:
    """The viewer executable of rerun-sdk (the `rerun` script beside python only wraps it)."""
    import rerun_cli
    return str(Path(rerun_cli.__file__).parent / "rerun")


@contextlib.contextmanager
def serve_recording(rrd: Path, web_port: int | None = None, grpc_port: int | None = None):
    """`rerun --web-viewer RRD` in the background; yields the page's URL."""
    web_port, grpc_port = web_port or free_port(), grpc_port or free_port()
    env = {**os.environ, "CI": "1"}  # CI: rerun sends no usage analytics
    proc = subprocess.Popen([rerun_binary(), "--web-viewer", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                             str(rrd)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(web_port, 30)
        yield viewer_url(web_port, grpc_port)
    finally:
        proc.terminate()
        proc.wait(10)


def wait_for_port(port: int, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.5)
    raise RuntimeError(f"nothing listens on port {port} after {timeout_s:.0f} s")


def main() -> int:
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording", nargs="?", help=".rrd to show")
    ap.add_argument("out", help="PNG to write")
    ap.add_argument("--datagen", action="store_true", help="generate a small procedural dataset and show it")
    ap.add_argument("--wait", type=float, default=90.0, help="seconds to let the viewer load and draw")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(args.recording) if args.recording else Path(tmp) / "dataset.rrd"
        if args.datagen:
            ds = Path(tmp) / "ds"
            env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
            subprocess.run([sys.executable, "-m", "datagen", "generate", "--config",
                            str(REPO / "configs" / "datagen" / "procedural.yaml"), f"out={ds}", "scenes.count=1",
                            "scenes.presets=[apartment]", "trajectories_per_scene=1", "render.width=160",
                            "render.height=120", "trajectory.keyframe_translation_m=0.5", "start_goal.max_geodesic_m=12",
                            "--quiet"], check=True, env=env, cwd=REPO)
            subprocess.run([sys.executable, "-m", "datagen", "inspect", str(ds), "--save", str(rrd), "--quiet"],
                           check=True, env=env, cwd=REPO)
        elif not args.recording:
            ap.error("give a recording or --datagen")
        with serve_recording(rrd) as url:
            screenshot(url, Path(args.out), args.wait)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
