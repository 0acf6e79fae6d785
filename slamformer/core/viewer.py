"""Viewer plumbing shared by the SLAM runner (`slamformer.slam.viewer`), `training.evaluate` and
`datagen inspect --viewer`: opening a rerun recording stream with the sinks asked for, the camera
archetypes both sides log, and reading a recording back.

rerun-sdk is the optional `viz` extra (`pip install -e ".[viz]"`). Nothing here imports it at
module import: `import slamformer.core.viewer` is free, and a run without a viewer never
loads rerun. A user mistake (rerun not installed, a bad save path, no display to spawn a
viewer on) raises `ViewerError`, which the CLIs print as one line (exit 2).

Where the data goes (`open_stream`):
- `save`: an `.rrd` file written as the run goes (`rerun PATH` opens it later, also
  half-written after an interrupted run);
- `live`: `spawn` a native viewer (needs a display), `connect` to a running one (`url`, e.g.
  `rerun` on your machine and `ssh -R 9876:localhost:9876 host` to the one that runs),
  `serve` a web viewer (gRPC on `grpc_port`, the page on `web_port`; the process keeps
  serving after the run until Ctrl-C), `off`, or `auto`: nothing live when `save` is given,
  else `spawn` where there is a display and a `ViewerError` naming the choices where there is
  none (a headless machine).
Torch-free.
"""
from __future__ import annotations

import logging
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install -e \".[viz]\" (or: pip install rerun-sdk)"
LIVE_MODES = ("auto", "spawn", "connect", "serve", "off")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"


class ViewerError(ValueError):
    """A viewer request that cannot be met (the CLIs print it as one line and exit 2)."""


def require_rerun():
    """The rerun module, or ViewerError naming the extra to install."""
    try:
        import rerun
    except ImportError as exc:
        raise ViewerError(f"the viewer needs rerun-sdk, which is not installed ({exc}): {INSTALL_HINT}") from None
    return rerun


def rerun_available() -> bool:
    import importlib.util
    return importlib.util.find_spec("rerun") is not None


def has_display() -> bool:
    """A native viewer window can open here (an X11 or Wayland display; macOS and Windows always)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_save_path(save: str, flag: str = "viewer.save") -> Path:
    """The recording path, checked before any work: an .rrd file whose folder exists or can be made."""
    what = _opt(flag, save)
    path = Path(save).expanduser()
    if path.suffix != ".rrd":
        raise ViewerError(f"{what}: a recording file must end in .rrd (rerun opens it by its extension)")
    if path.is_dir():
        raise ViewerError(f"{what}: is a folder; give a file name such as {path / 'run.rrd'}")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise ViewerError(f"{what}: {parent} is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ViewerError(f"{what}: cannot create {parent} ({exc.strerror or exc})") from None
    if not os.access(parent, os.W_OK):
        raise ViewerError(f"{what}: {parent} is not writable")
    return path


def _opt(flag: str, value: str) -> str:
    """How a user writes an option: `viewer.live=serve` (config key) or `--viewer serve` (flag)."""
    return f"{flag} {value}" if flag.startswith("-") else f"{flag}={value}"


def resolve_live(live: str, save: str, flag: str = "viewer.live", save_flag: str = "viewer.save") -> str:
    """The live mode `auto` stands for here, or ViewerError when nothing could be shown.
    `flag` / `save_flag`: how the caller's users spell the two options (for the messages)."""
    if live not in LIVE_MODES:
        raise ViewerError(f"{_opt(flag, live)}: must be one of {LIVE_MODES}")
    if live == "auto":
        if save:
            return "off"
        if has_display():
            return "spawn"
        raise ViewerError(f"no display here (DISPLAY is not set) to open a viewer window on: write a recording with "
                          f"{_opt(save_flag, 'run.rrd')} (then `rerun run.rrd` where there is a screen), serve a web "
                          f"viewer with {_opt(flag, 'serve')}, or stream to a viewer elsewhere with {_opt(flag, 'connect')}")
    if live == "off" and not save:
        raise ViewerError(f"{_opt(flag, 'off')} and no recording file: nothing would be shown or written "
                          f"(give {_opt(save_flag, 'PATH')})")
    if live == "spawn" and not has_display():
        raise ViewerError(f"{_opt(flag, 'spawn')}: no display here (DISPLAY is not set); use {_opt(save_flag, 'PATH')}, "
                          f"{_opt(flag, 'serve')} or {_opt(flag, 'connect')}")
    return live


@dataclass
class Stream:
    """An open recording stream and where it goes."""

    rec: object                      # rerun.RecordingStream
    rr: object                       # the rerun module
    save: Path | None
    live: str                        # resolved: spawn | connect | serve | off
    url: str = ""                    # the gRPC URL streamed to (spawn, connect, serve)
    web_url: str = ""                # serve: the page to open
    closed: bool = field(default=False)

    def close(self, wait_if_serving: bool = True) -> None:
        """Flush everything to the sinks; `serve` keeps serving until Ctrl-C (the web viewer
        reads from this process)."""
        if self.closed:
            return
        try:
            self.rec.flush()
        except RuntimeError as exc:  # a viewer that went away mid-run: the outputs and the file are still fine
            log.warning("viewer: not everything reached %s (%s)", self.url or "the viewer", str(exc).splitlines()[0])
        if self.live == "serve" and wait_if_serving:
            import time
            log.info("viewer: the run is done; the web viewer keeps serving it at %s until Ctrl-C", self.web_url)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                log.info("viewer: stopped serving")
        self.rec.disconnect()  # closes the file sink: the .rrd is complete (footer written)
        self.closed = True
        if self.save is not None:
            log.info("recording written: %s (open it with: rerun %s)", self.save, self.save)


def _listening(url: str, timeout_s: float = 0.0) -> bool:
    """Whether something accepts TCP connections at the host:port of a rerun gRPC URL."""
    import socket
    import time
    from urllib.parse import urlparse
    parsed = urlparse(url.replace("rerun+http", "http", 1).replace("rerun+https", "https", 1).replace("rerun://", "https://", 1))
    host, port = parsed.hostname or "127.0.0.1", parsed.port or 9876
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0):
                return True
        except OSError:
            if time.monotonic() >= t_end:
                return False
            time.sleep(0.25)


def _rerun_executable() -> str | None:
    """The `rerun` viewer binary of this environment (a venv's bin/ need not be on PATH)."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


def open_stream(app_id: str, *, save: str = "", live: str = "auto", url: str = "", grpc_port: int = 9876,
                web_port: int = 9090, blueprint=None, name: str = "", live_flag: str = "viewer.live",
                save_flag: str = "viewer.save") -> Stream:
    """A new recording stream (its own, not rerun's global one) sending to the sinks asked
    for (see the module doc). Raises ViewerError for a user mistake."""
    rr = require_rerun()
    path = check_save_path(save, save_flag) if save else None
    mode = resolve_live(live, save, live_flag, save_flag)
    rec = rr.RecordingStream(app_id)
    if name:
        rec.send_recording_name(name)
    sinks = []
    stream = Stream(rec, rr, path, mode)
    if path is not None:
        sinks.append(rr.FileSink(str(path)))
    if mode == "spawn":
        try:
            rr.spawn(port=grpc_port, connect=False, executable_path=_rerun_executable(), recording=rec)
        except Exception as exc:  # the binary missing or failing to start: the user's environment
            raise ViewerError(f"{_opt(live_flag, 'spawn')}: could not start the rerun viewer ({exc}); "
                              f"use {_opt(save_flag, 'PATH')} and open the file later") from None
        stream.url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        if not _listening(stream.url, timeout_s=5.0):  # it exits at once without a usable graphics driver
            raise ViewerError(f"{_opt(live_flag, 'spawn')}: the rerun viewer did not start (its messages above say why, "
                              f"e.g. a graphics driver it cannot draw with); use {_opt(save_flag, 'PATH')} and open the "
                              f"file elsewhere, or {_opt(live_flag, 'serve')} for a web viewer")
    elif mode == "connect":
        stream.url = url or DEFAULT_URL
        if not _listening(stream.url):
            raise ViewerError(f"{_opt(live_flag, 'connect')}: no viewer listens at {stream.url}; start one there "
                              f"(`rerun`, or through `ssh -R 9876:localhost:9876` from the machine that has it)")
    if stream.url:
        sinks.append(rr.GrpcSink(stream.url))
    if mode == "serve":
        try:
            server = rr.GrpcServerSink(port=grpc_port)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
        except Exception as exc:  # a port in use
            raise ViewerError(f"{_opt(live_flag, 'serve')}: could not serve on ports {grpc_port} (gRPC) / {web_port} "
                              f"(web page) ({exc}); is another viewer or run serving there? Choose other ports") from None
        sinks.append(server)
        from urllib.parse import quote
        stream.url = f"rerun+http://localhost:{grpc_port}/proxy"  # server.uri names 0.0.0.0, the bind address
        stream.web_url = f"http://localhost:{web_port}/?url={quote(stream.url, safe='')}"
        log.info("viewer: serving the web viewer at %s (from another machine: ssh -L %d:localhost:%d -L %d:localhost:%d)",
                 stream.web_url, web_port, web_port, grpc_port, grpc_port)
    if sinks:
        rec.set_sinks(*sinks)
    if blueprint is not None:
        rec.send_blueprint(blueprint)
    return stream


# ---------------------------------------------------------------- what both sides log
def transform(rr, cam2world: np.ndarray):
    """Transform3D of a camera-to-world pose (rotation as the full 3x3, so nothing is lost)."""
    T = np.asarray(cam2world, dtype=np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def pinhole(rr, K: np.ndarray, width: int, height: int, plane: float | None = None, color=None):
    """Pinhole of an OpenCV camera (x right, y down, z forward: rerun's default RDF)."""
    return rr.Pinhole(image_from_camera=np.asarray(K, dtype=np.float64), resolution=[width, height],
                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=plane, color=color)


# ---------------------------------------------------------------- reading a recording back
def read_recording(path: str | Path) -> dict[str, list[dict]]:
    """Every logged row of a recording, by entity path: {"/world/camera": [row, ...]} with each
    row {timeline: value, "Archetype:component": python value} in logging order (static rows
    have no timeline). Uses rerun's own reader (`rerun.chunk.RrdReader`)."""
    require_rerun()
    from rerun.chunk import RrdReader
    rows: dict[str, list[tuple[bytes, dict]]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names}
        ids = cols.pop("rerun.controls.RowId")
        cols.pop("log_time", None)
        for i, row_id in enumerate(ids):
            rows.setdefault(chunk.entity_path, []).append((row_id, {k: v[i] for k, v in cols.items() if v[i] is not None}))
    return {e: [r for _, r in sorted(v, key=lambda x: x[0])] for e, v in rows.items()}


def component(row: dict, name: str):
    """One component of a row, unwrapped from its one-element batch ("Transform3D:translation")."""
    value = row[name]
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def pose_of(row: dict) -> np.ndarray:
    """The 4x4 camera-to-world a `transform()` row holds (rerun stores the 3x3 column-major)."""
    T = np.eye(4)
    T[:3, 3] = component(row, "Transform3D:translation")
    T[:3, :3] = np.asarray(component(row, "Transform3D:mat3x3"), dtype=np.float64).reshape(3, 3).T
    return T


def latest(rows: list[dict], timeline: str = "frame") -> dict:
    """The row a viewer shows at the end of `timeline` (largest time, last logged among equals)."""
    timed = [r for r in rows if timeline in r]
    if not timed:
        return rows[-1]
    end = max(r[timeline] for r in timed)
    return [r for r in timed if r[timeline] == end][-1]
