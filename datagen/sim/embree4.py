"""Primary-ray casting in 8-ray packets through Embree 4's C API. Torch-free.

embreex's `EmbreeScene.run` traces one ray at a time (rtcIntersect1). Camera rays are coherent,
so packets of 4x2 neighbouring pixels traversed together (rtcIntersect8) are about 1.5x faster
on the target machine (measured on a 1 M-triangle scene, 518x392). The library is the
libembree4 that the embreex wheel bundles (no extra dependency), reached with ctypes; the packet
loop is a numba kernel that calls rtcIntersect8 directly and also builds the rays, so no Python
runs per packet.

`available()` says whether the library and its symbols were found; callers fall back to
embreex's single-ray path otherwise. Struct layout (embree4/rtcore_ray.h, N = 8): RTCRay8 is
12 arrays of N 32-bit values (org_x, org_y, org_z, tnear, dir_x, dir_y, dir_z, time, tfar, mask,
id, flags), followed by RTCHit8 (Ng_x, Ng_y, Ng_z, u, v, primID, geomID, instID...); the packet
buffer is over-allocated so that trailing hit fields of any build fit.
"""
from __future__ import annotations

import ctypes
import glob
import logging
import os
from typing import Optional

import numba
import numpy as np
from llvmlite import binding as llvm

log = logging.getLogger(__name__)

PACKET = 8  # rays per packet (a 4 x 2 pixel tile)
TILE_W, TILE_H = 4, 2
_INVALID = 0xFFFFFFFF
_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003
_RTC_BUILD_QUALITY_HIGH = 2  # slower build, faster traversal: scenes render thousands of frames

_lib = None
# rtcIntersect8(const int* valid, RTCScene, RTCRayHit8*, RTCIntersectArguments*), pointers as
# integers. Declared by symbol name and registered with LLVM once the library is loaded, so the
# kernel below can be cached on disk (a ctypes function object would pin a per-process address).
_rtc_intersect8 = numba.types.ExternalFunction(
    "rtcIntersect8", numba.types.void(numba.types.intp, numba.types.intp, numba.types.intp, numba.types.intp))


def _load_library() -> Optional[ctypes.CDLL]:
    global _lib
    if _lib is not None:
        return _lib or None
    try:
        import embreex

        candidates = sorted(glob.glob(os.path.join(os.path.dirname(embreex.__file__), "..", "embreex.libs", "libembree4*")))
        candidates += ["libembree4.so.4", "libembree4.so"]
        lib = None
        for name in candidates:
            try:
                lib = ctypes.CDLL(name)
                break
            except OSError:
                continue
        if lib is None:
            _lib = False
            return None
        P = ctypes.c_void_p
        lib.rtcNewDevice.restype, lib.rtcNewDevice.argtypes = P, [ctypes.c_char_p]
        lib.rtcNewScene.restype, lib.rtcNewScene.argtypes = P, [P]
        lib.rtcNewGeometry.restype, lib.rtcNewGeometry.argtypes = P, [P, ctypes.c_int]
        lib.rtcSetSharedGeometryBuffer.argtypes = [P, ctypes.c_int, ctypes.c_uint, ctypes.c_int, P,
                                                   ctypes.c_size_t, ctypes.c_size_t, ctypes.c_size_t]
        lib.rtcCommitGeometry.argtypes = [P]
        lib.rtcAttachGeometry.restype, lib.rtcAttachGeometry.argtypes = ctypes.c_uint, [P, P]
        lib.rtcReleaseGeometry.argtypes = [P]
        lib.rtcSetSceneBuildQuality.argtypes = [P, ctypes.c_int]
        lib.rtcCommitScene.argtypes = [P]
        lib.rtcReleaseScene.argtypes = [P]
        lib.rtcReleaseDevice.argtypes = [P]
        lib.rtcGetDeviceError.restype, lib.rtcGetDeviceError.argtypes = ctypes.c_int, [P]
        llvm.add_symbol("rtcIntersect8", ctypes.cast(lib.rtcIntersect8, P).value)
        _lib = lib
    except (ImportError, AttributeError, OSError) as exc:
        log.debug("Embree 4 packet API unavailable: %s", exc)
        _lib = False
        return None
    return lib


def available() -> bool:
    return _load_library() is not None


class PacketScene:
    """One triangle mesh in an Embree 4 scene, traced by `trace_camera`. Keeps the vertex and
    index buffers alive (Embree shares them, without copying)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        lib = _load_library()
        if lib is None:
            raise RuntimeError("the Embree 4 library bundled with embreex was not found")
        self._lib = lib
        # Embree reads vertex buffers with 16-byte loads: pad one element past the end.
        self._vertices = np.zeros((len(vertices) + 1, 3), np.float32)
        self._vertices[:-1] = vertices
        self._faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise RuntimeError("rtcNewDevice failed")
        self.ptr = lib.rtcNewScene(self._device)
        lib.rtcSetSceneBuildQuality(self.ptr, _RTC_BUILD_QUALITY_HIGH)
        geom = lib.rtcNewGeometry(self._device, _RTC_GEOMETRY_TYPE_TRIANGLE)
        lib.rtcSetSharedGeometryBuffer(geom, _RTC_BUFFER_TYPE_VERTEX, 0, _RTC_FORMAT_FLOAT3,
                                       self._vertices.ctypes.data, 0, 12, len(vertices))
        lib.rtcSetSharedGeometryBuffer(geom, _RTC_BUFFER_TYPE_INDEX, 0, _RTC_FORMAT_UINT3,
                                       self._faces.ctypes.data, 0, 12, len(self._faces))
        lib.rtcCommitGeometry(geom)
        lib.rtcAttachGeometry(self.ptr, geom)
        lib.rtcReleaseGeometry(geom)
        lib.rtcCommitScene(self.ptr)
        err = lib.rtcGetDeviceError(self._device)
        if err != 0:
            self.close()
            raise RuntimeError(f"Embree scene build failed with error code {err}")

    def close(self) -> None:
        if getattr(self, "ptr", None):
            self._lib.rtcReleaseScene(self.ptr)
            self.ptr = None
        if getattr(self, "_device", None):
            self._lib.rtcReleaseDevice(self._device)
            self._device = None


@numba.njit(nogil=True, cache=True)
def _trace(scene_ptr, fx, fy, cx, cy, skew, width, row0, row1, rot, origin, prim, bu, bv, tfar, normals, dirs):
    """Trace pixel rows [row0, row1) in 4x2 packets; see trace_camera."""
    N = PACKET
    buf = np.empty(48 * N + 16, np.float32)  # RTCRayHit8 (+ slack), 64-byte aligned below
    off = ((64 - buf.ctypes.data % 64) % 64) // 4
    rh = buf[off:off + 48 * N - 16]
    rhu = rh.view(np.uint32)
    vbuf = np.empty(N + 16, np.int32)
    voff = ((64 - vbuf.ctypes.data % 64) % 64) // 4
    valid = vbuf[voff:voff + N]
    pix = np.empty(N, np.int64)
    for ty in range(row0, row1, TILE_H):
        for tx in range(0, width, TILE_W):
            k = 0
            for v in range(ty, ty + TILE_H):
                y = (v - cy) / fy
                for u in range(tx, tx + TILE_W):
                    if u < width and v < row1:
                        x = (u - cx - skew * y) / fx
                        dx = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2]
                        dy = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2]
                        dz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2]
                        i = (v - row0) * width + u
                        dirs[i, 0] = dx
                        dirs[i, 1] = dy
                        dirs[i, 2] = dz
                        valid[k] = -1
                        pix[k] = i
                        rh[k] = origin[0]
                        rh[N + k] = origin[1]
                        rh[2 * N + k] = origin[2]
                        rh[3 * N + k] = 0.0  # tnear
                        rh[4 * N + k] = dirs[i, 0]
                        rh[5 * N + k] = dirs[i, 1]
                        rh[6 * N + k] = dirs[i, 2]
                        rh[7 * N + k] = 0.0  # time
                        rh[8 * N + k] = np.inf  # tfar
                        rhu[9 * N + k] = 0xFFFFFFFF  # mask
                        rhu[10 * N + k] = k  # id
                        rhu[11 * N + k] = 0  # flags
                        rhu[17 * N + k] = 0xFFFFFFFF  # primID
                        rhu[18 * N + k] = 0xFFFFFFFF  # geomID
                    else:
                        valid[k] = 0
                        pix[k] = -1
                    k += 1
            _rtc_intersect8(valid.ctypes.data, scene_ptr, rh.ctypes.data, 0)
            for k in range(N):
                i = pix[k]
                if i < 0:
                    continue
                if rhu[18 * N + k] == 0xFFFFFFFF:
                    prim[i] = -1
                    tfar[i] = 0.0
                else:
                    prim[i] = rhu[17 * N + k]
                    tfar[i] = rh[8 * N + k]
                    bu[i] = rh[15 * N + k]
                    bv[i] = rh[16 * N + k]
                    normals[i, 0] = rh[12 * N + k]
                    normals[i, 1] = rh[13 * N + k]
                    normals[i, 2] = rh[14 * N + k]



def trace_camera(scene: PacketScene, K: np.ndarray, width: int, row0: int, row1: int, rot: np.ndarray,
                 origin: np.ndarray, out: dict) -> None:
    """First hits of the camera rays of pixel rows [row0, row1) into `out`'s arrays (primID -1
    and tfar 0 on a miss; u, v, Ng as Embree gives them; dirs = world directions, camera z = 1)."""
    _trace(scene.ptr, K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], width, row0, row1,
            np.ascontiguousarray(rot, dtype=np.float64), np.asarray(origin, dtype=np.float32),
            out["primID"], out["u"], out["v"], out["tfar"], out["Ng"], out["dirs"])
