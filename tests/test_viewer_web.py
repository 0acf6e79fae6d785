"""rerun's web viewer, screenshotted by a headless Chromium (software WebGL), shows a SLAM run:
once served live by the run itself (`viewer.live=serve`, waiting for Ctrl-C after the run) and
once from the saved .rrd (`rerun --web-viewer FILE`). The frames are magenta, so the keyframe
panel and the 3D view (its image plane, the points' colours) must show magenta: a viewer that
is still loading, blank, or shows another recording fails. Skips without rerun-sdk or Chromium."""
import io
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from slamformer.core.viewer import rerun_available

# benchmarks.viewer_screenshot, not benchmarks/ on sys.path: that would shadow the datagen
# package with benchmarks/datagen.py here and in spawned workers of later tests
from benchmarks.viewer_screenshot import find_chromium, free_port, screenshot, serve_recording, viewer_url

REPO = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not rerun_available(), reason="rerun-sdk is not installed (the viz extra: pip install -e '.[viz]')"),
    pytest.mark.skipif(find_chromium() is None, reason="no chromium binary (e.g. apt install chromium)"),
]


def magenta_share(png: bytes, x0: float, x1: float, y0: float, y1: float) -> float:
    from PIL import Image
    im = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w = im.shape[:2]
    box = im[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
    r, g, b = box[..., 0], box[..., 1], box[..., 2]
    return float(((r > 150) & (b > 150) & (g < 100)).mean())


def shows_the_run(png: bytes) -> bool:
    """The keyframe panel (right column, top) is mostly magenta, and the 3D view holds some."""
    return magenta_share(png, 0.76, 1.0, 0.08, 0.45) > 0.3 and magenta_share(png, 0.0, 0.74, 0.05, 0.95) > 0.002


def write_magenta_frames(folder: Path, n: int) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        small = np.stack([rng.integers(200, 250, (3, 4)), rng.integers(0, 40, (3, 4)), rng.integers(200, 250, (3, 4))], -1)
        cv2.imwrite(str(folder / f"frame{i:06d}.png"), cv2.resize(small.astype(np.uint8), (42, 30)))  # BGR = RGB here


def test_web_viewer_shows_the_run_live_and_from_the_file(tmp_path):
    from _model_helpers import active_tiny
    from slamformer.checkpoint import save_model
    ckpt = save_model(active_tiny(seed=1), tmp_path / "model.safetensors")
    write_magenta_frames(tmp_path / "in", 5)
    web, grpc = free_port(), free_port()
    rrd = tmp_path / "run.rrd"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "CI": "1"}  # CI: rerun sends no usage analytics
    proc = subprocess.Popen([sys.executable, "-m", "slamformer.slam", "--checkpoint", str(ckpt), "--input", str(tmp_path / "in"),
                             "--out", str(tmp_path / "out"), "image_width=42", "keyframe.mode=all", "backend.every=3",
                             "viewer=rerun", "viewer.live=serve", f"viewer.save={rrd}", f"viewer.web_port={web}",
                             f"viewer.grpc_port={grpc}"], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True)
    serving, lines = threading.Event(), []

    def read():
        for line in proc.stderr:
            lines.append(line)
            if "keeps serving" in line:
                serving.set()
    threading.Thread(target=read, daemon=True).start()
    try:
        assert serving.wait(300), "".join(lines[-20:])
        live = screenshot(viewer_url(web, grpc), tmp_path / "live.png", wait_s=180, done=shows_the_run)
    finally:
        proc.send_signal(signal.SIGINT)  # the served run ends on Ctrl-C, its outputs already written
        rc = proc.wait(60)
    assert rc == 0, "".join(lines[-20:])
    assert (tmp_path / "out" / "trajectory.txt").is_file()
    assert shows_the_run(live), f"the live web viewer does not show the run: look at {tmp_path / 'live.png'}"
    with serve_recording(rrd) as url:  # the recording, opened later
        saved = screenshot(url, tmp_path / "saved.png", wait_s=180, done=shows_the_run)
    assert shows_the_run(saved), f"the saved recording does not show the run: look at {tmp_path / 'saved.png'}"
