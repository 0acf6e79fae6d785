"""Frame sources for the SLAM CLI, each yielding (rgb uint8 (H, W, 3), timestamp, name):

- an image folder (`folder_frames`): every image file (png, jpg, jpeg, bmp, tif, tiff, webp)
  whose name does not contain "depth", sorted by the first number in the file name, which is
  also the timestamp (as published, demo.py:557-569): TUM `rgb/1305031102.175304.png` ->
  1305031102.175304, 7-Scenes `frame-000123.color.png` -> 123.0, Replica `frame000123.jpg`
  -> 123.0. A folder holding no images but an `rgb/` subfolder (a TUM sequence) reads that.
  If no file name holds a number the name order is used and the timestamp is the index;
  a mix of numbered and unnumbered names is an error naming a file.
- a video file (`video_frames`, opencv): timestamps in seconds from the container.
- standard input (`stream_frames`, `--input -`), one of two formats told apart by the first
  bytes: (a) concatenated encoded images, PNG or JPEG (e.g. `cat *.png |` or
  `ffmpeg -i cam -f image2pipe -c:v png -`), timestamps = frame index; (b) text, one frame per
  line: `PATH` or `TIMESTAMP PATH` (e.g. `ls rgb/*.png |`), lines starting with '#' skipped.
Errors are `InputError` naming the file and the problem. Imports numpy and opencv.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import BinaryIO, Iterator

import cv2
import numpy as np

from slamformer.slam.runner import InputError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
_NUMBER = re.compile(r"\d+(?:\.\d+)?")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

Frame = tuple[np.ndarray, float, str]


def first_number(name: str) -> float | None:
    """The first integer-or-decimal number in a file name's stem (utils.py:33-40)."""
    stem = name
    for suffix in IMAGE_SUFFIXES:
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    m = _NUMBER.search(stem)
    return float(m.group()) if m else None


def read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{path}: unreadable image (not an image file, or corrupt)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # the network takes RGB (published defect 1: BGR)


def list_folder(folder: Path) -> list[tuple[Path, float]]:
    """Image files of a folder in frame order with their timestamps."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
             and "depth" not in p.name.lower()]
    if not files and (folder / "rgb").is_dir():
        return list_folder(folder / "rgb")
    if not files:
        raise InputError(f"{folder}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))}) in the folder")
    numbers = {p: first_number(p.name) for p in files}
    unnumbered = [p for p, n in numbers.items() if n is None]
    if unnumbered and len(unnumbered) < len(files):
        raise InputError(f"{unnumbered[0]}: no number in the file name, but other files have one "
                         "(timestamps and order come from the numbers in the names)")
    if unnumbered:
        return [(p, float(i)) for i, p in enumerate(sorted(files))]
    ordered = sorted(files, key=lambda p: (numbers[p], p.name))
    stamps = [numbers[p] for p in ordered]
    for a, b, pa, pb in zip(stamps, stamps[1:], ordered, ordered[1:]):
        if a == b:
            raise InputError(f"{pb}: same timestamp {b} as {pa.name} (from the numbers in the names)")
    return [(p, numbers[p]) for p in ordered]


def folder_frames(folder: Path) -> Iterator[Frame]:
    for path, ts in list_folder(folder):
        yield read_image(path), ts, str(path)


def video_frames(path: Path) -> Iterator[Frame]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: opencv cannot open the video")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    try:
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            msec = cap.get(cv2.CAP_PROP_POS_MSEC)
            ts = msec / 1000.0 if msec and msec > 0 else (i / fps if fps > 0 else float(i))
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), ts, f"{path} frame {i}"
            i += 1
        if i == 0:
            raise InputError(f"{path}: the video has no decodable frames")
    finally:
        cap.release()


# ---------------------------------------------------------------- standard input
def _read_exact(f: BinaryIO, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise InputError(f"standard input: truncated {what}")
    return data


def _png_rest(f: BinaryIO) -> bytes:
    """The chunks of one PNG after its signature, up to and including IEND."""
    out = bytearray()
    while True:
        head = _read_exact(f, 8, "PNG chunk header")
        length = int.from_bytes(head[:4], "big")
        out += head + _read_exact(f, length + 4, "PNG chunk")
        if head[4:8] == b"IEND":
            return bytes(out)


def _jpeg_rest(f: BinaryIO) -> bytes:
    """The segments of one JPEG after its SOI, up to and including EOI. Entropy-coded data
    after SOS is scanned for the next marker (0xFF not followed by 0x00 or RSTn)."""
    out = bytearray()
    while True:
        marker = _read_exact(f, 2, "JPEG marker")
        while marker[1:2] == b"\xff":  # fill bytes
            marker = marker[1:] + _read_exact(f, 1, "JPEG marker")
        if marker[0] != 0xFF:
            raise InputError("standard input: malformed JPEG (expected a marker)")
        out += marker
        code = marker[1]
        if code == 0xD9:
            return bytes(out)
        if 0xD0 <= code <= 0xD7 or code == 0x01:
            continue
        length = int.from_bytes(_read_exact(f, 2, "JPEG segment length"), "big")
        out += length.to_bytes(2, "big") + _read_exact(f, length - 2, "JPEG segment")
        if code == 0xDA:  # start of scan: copy entropy-coded bytes up to the next marker
            while True:
                b = _read_exact(f, 1, "JPEG scan data")
                if b != b"\xff":
                    out += b
                    continue
                nxt = _read_exact(f, 1, "JPEG scan data")
                if nxt == b"\x00" or 0xD0 <= nxt[0] <= 0xD7:
                    out += b + nxt
                    continue
                # a real marker: push it back into the segment loop
                f = _Prefixed(b + nxt, f)
                break


class _Prefixed:
    """A binary reader with some bytes pushed back in front."""

    def __init__(self, prefix: bytes, f: BinaryIO) -> None:
        self.prefix, self.f = prefix, f

    def read(self, n: int) -> bytes:
        head, self.prefix = self.prefix[:n], self.prefix[n:]
        return head + (self.f.read(n - len(head)) if n > len(head) else b"")


def _decode(data: bytes, where: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"{where}: does not decode as an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encoded_image_stream(f: BinaryIO) -> Iterator[Frame]:
    """Concatenated PNG / JPEG images from a binary stream."""
    i = 0
    reader = f
    while True:
        head = reader.read(2)
        if not head:
            return
        where = f"standard input image {i}"
        if head == PNG_SIGNATURE[:2]:
            sig = head + _read_exact(reader, 6, "PNG signature")
            if sig != PNG_SIGNATURE:
                raise InputError(f"{where}: malformed PNG signature")
            data = sig + _png_rest(reader)
        elif head == b"\xff\xd8":
            data = head + _jpeg_rest(reader)
        elif head.strip() == b"":
            continue  # trailing whitespace between images
        else:
            raise InputError(f"{where}: neither PNG nor JPEG (starts with {head!r})")
        yield _decode(data, where), float(i), where
        i += 1


def path_list_stream(lines: Iterator[str]) -> Iterator[Frame]:
    """`PATH` or `TIMESTAMP PATH` per line."""
    i = 0
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(maxsplit=1)
        ts = float(i)
        path = line
        if len(parts) == 2:
            try:
                ts, path = float(parts[0]), parts[1]
            except ValueError:
                path = line
        p = Path(path)
        if not p.is_file():
            raise InputError(f"standard input line {lineno}: {p}: no such image file")
        yield read_image(p), ts, str(p)
        i += 1


def stream_frames(f: BinaryIO | None = None) -> Iterator[Frame]:
    f = f or sys.stdin.buffer
    head = f.read(2)
    if not head:
        raise InputError("standard input: empty (pipe PNG/JPEG images or a list of image paths)")
    rest = _Prefixed(head, f)
    if head in (PNG_SIGNATURE[:2], b"\xff\xd8"):
        yield from encoded_image_stream(rest)
    else:
        def lines():
            buf = b""
            while True:
                chunk = rest.read(65536)
                if not chunk:
                    break
                buf += chunk
                *done, buf = buf.split(b"\n")
                for d in done:
                    yield d.decode("utf-8", errors="replace")
            if buf:
                yield buf.decode("utf-8", errors="replace")
        yield from path_list_stream(lines())


def open_input(spec: str) -> Iterator[Frame]:
    """'-' (standard input), an image folder or a video file."""
    if spec == "-":
        return stream_frames()
    path = Path(spec)
    if path.is_dir():
        return folder_frames(path)
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise InputError(f"{path}: a single image; give the folder holding the sequence")
        return video_frames(path)
    raise InputError(f"{path}: no such file or folder")
