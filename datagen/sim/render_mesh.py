"""Flatten a textured glTF/GLB scene into the arrays the ray caster shades from. Torch-free.

A scene (HM3D's "glb" release, our procedural scenes) is a graph of many geometries, each with
its own material: a base-colour texture (times the base-colour factor), a constant colour, or
per-vertex colours. Merging the textures into one atlas would resample them, so each triangle
keeps a material id and each material points at its own texture, stored once in one flat byte
buffer. Node transforms are applied, so vertices are in the world frame (glTF Y-up, metres).

UV convention: trimesh flips glTF's V on load (v points up, OBJ style) while images are stored
top row first, so texel row = (1 - v) * height.

Each texture is stored with its mipmap pyramid (2x2 box-filtered levels down to 1 pixel), and
each textured triangle with its texel density (level-0 texels per metre of surface): ray casting
has no screen-space derivatives, so the shading kernel picks the level from the pixel's
footprint on the surface. Without it distant surfaces alias, and fetching full-resolution
texels scattered over tens of megabytes per frame costs more than the ray casting.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .shading import TEXEL_LANE

log = logging.getLogger(__name__)

# Material kinds understood by the shading kernel (datagen.sim.raycast).
KIND_FACE_COLOR = 0  # constant colour per triangle (base-colour factor or face colours)
KIND_TEXTURE = 1  # bilinear texture lookup times the base-colour factor
KIND_VERTEX_COLOR = 2  # barycentric interpolation of per-vertex colours
KIND_TEXTURE_VERTEX_COLOR = 3  # texture times factor times per-vertex colour (glTF COLOR_0 on a textured
# primitive: how baked lighting reaches a tiled texture, see datagen.scenes.lighting)

DEFAULT_COLOR = (180, 180, 180)  # geometry with no material at all


@dataclass
class RenderMesh:
    """One triangle soup with everything needed to shade a hit.

    vertices (V, 3) float32 world frame; faces (F, 3) int32; vertex_colors (V, 3) uint8;
    face_colors (F, 3) uint8;
    materials: material_kind (M,) int32, material_texture (M,) int32 texture index (-1 for none),
    material_factor (M, 3) float32 in [0, 1]; face_attr (F, 8) float32: the three corners' UVs
    (u0 v0 u1 v1 u2 v2, zeros where untextured), the level-0 texel density in texels per metre,
    the material id (`face_material`); packed into one 32-byte record because the shading
    kernel's cost is its random reads per hit triangle;
    textures with mip levels: tex_texels flat int64, one texel each (`pack_texels`: a bilinear
    lookup reads four words instead of twelve bytes), tex_offset (T, L) int64 texel
    index of each level, tex_width / tex_height (T, L) int32 per level, tex_levels (T,) int32
    level counts.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    face_colors: np.ndarray
    material_kind: np.ndarray
    material_texture: np.ndarray
    material_factor: np.ndarray
    face_attr: np.ndarray
    tex_texels: np.ndarray
    tex_offset: np.ndarray
    tex_width: np.ndarray
    tex_height: np.ndarray
    tex_levels: np.ndarray

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def face_material(self) -> np.ndarray:
        """(F,) int32 material id of each face (stored in face_attr[:, 7])."""
        return self.face_attr[:, 7].astype(np.int32)

    def to_trimesh(self):
        """The geometry alone as a trimesh.Trimesh (world frame), e.g. for navigation."""
        import trimesh

        return trimesh.Trimesh(self.vertices.astype(np.float64), self.faces, process=False)


def _rgb_of(color) -> np.ndarray:
    c = np.asarray(color, dtype=np.float64).reshape(-1)[:3]
    if c.max(initial=0.0) <= 1.0 and np.asarray(color).dtype.kind == "f":
        c = c * 255.0
    return np.clip(np.round(c), 0, 255).astype(np.uint8)


def _image_to_rgb(image) -> np.ndarray:
    """PIL image (any mode) or array -> contiguous (H, W, 3) uint8."""
    if hasattr(image, "convert"):
        image = image.convert("RGB")
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.dtype != np.uint8:
        arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr[..., :3])


MAX_MIP_LEVELS = 16  # 32768-pixel textures at most


def mip_pyramid(image: np.ndarray) -> list[np.ndarray]:
    """Level 0 = image (H, W, 3) uint8, then 2x2 box-filtered halvings down to 1 pixel."""
    from PIL import Image

    levels = [image]
    pil = Image.fromarray(image)
    while max(levels[-1].shape[:2]) > 1 and len(levels) < MAX_MIP_LEVELS:
        h, w = levels[-1].shape[:2]
        pil = pil.resize((max(1, w // 2), max(1, h // 2)), Image.BOX)
        levels.append(np.ascontiguousarray(np.asarray(pil)))
    return levels


def pack_texels(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H * W,) int64 r | g << L | b << 2L (L = shading.TEXEL_LANE), row by row.

    The channels sit in the lanes that the bilinear filter weights them in, so it needs no
    unpacking per texel: 7-12 % faster rendering of textured scenes than uint32 r | g << 8 | b << 16
    unpacked in the lookup (same-process A/B, benchmarks/render.py's scenes), for 8 bytes per
    texel instead of 4 (a 2048 x 2048 texture with its mip levels: 45 MB)."""
    rgb = image.reshape(-1, 3).astype(np.int64)
    return rgb[:, 0] | (rgb[:, 1] << TEXEL_LANE) | (rgb[:, 2] << (2 * TEXEL_LANE))


def texel_density(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(F,) level-0 texels per metre of each triangle: sqrt(texel area / surface area)."""
    p = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    t = uv[faces].astype(np.float64) * [width, height]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    tex_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        density = np.sqrt(tex_area / area)
    return np.where(np.isfinite(density), density, 0.0).astype(np.float32)


def _material_of(geom):
    """(kind, image or None, factor rgb uint8, vertex colours or None, face colours or None)."""
    visual = geom.visual
    n_v = len(geom.vertices)
    kind_name = getattr(visual, "kind", None)
    if kind_name == "texture" or hasattr(visual, "material"):
        mat = getattr(visual, "material", None)
        image = None
        factor = np.array(DEFAULT_COLOR, np.uint8)
        if mat is not None:
            # PBRMaterial (what glTF loads as) or SimpleMaterial (built in code).
            image = getattr(mat, "baseColorTexture", None)
            if image is None:
                image = getattr(mat, "image", None)
            f = getattr(mat, "baseColorFactor", None)
            if f is None:
                f = getattr(mat, "diffuse", None)
            if f is not None:
                factor = _rgb_of(f)
            elif image is not None:
                factor = np.array([255, 255, 255], np.uint8)
        uv = getattr(visual, "uv", None)
        if image is not None and uv is not None and len(uv) == n_v:
            color = getattr(visual, "vertex_attributes", {}).get("color")
            if color is not None and len(color) == n_v:  # glTF COLOR_0 beside the texture
                return KIND_TEXTURE_VERTEX_COLOR, image, factor, _rgb_rows(color), None
            return KIND_TEXTURE, image, factor, None, None
        return KIND_FACE_COLOR, None, factor, None, None
    if kind_name == "vertex":
        return KIND_VERTEX_COLOR, None, np.array([255, 255, 255], np.uint8), _rgb_rows(visual.vertex_colors), None
    if kind_name == "face":
        return KIND_FACE_COLOR, None, np.array([255, 255, 255], np.uint8), None, _rgb_rows(visual.face_colors)
    return KIND_FACE_COLOR, None, np.array(DEFAULT_COLOR, np.uint8), None, None


def _rgb_rows(colors) -> np.ndarray:
    """(n, 3+) colours -> (n, 3) uint8; floats are read as glTF's normalised [0, 1]."""
    c = np.asarray(colors)[:, :3]
    if c.dtype.kind == "f":
        c = np.clip(np.round(c * 255.0), 0, 255)
    return np.ascontiguousarray(c.astype(np.uint8))


def from_trimesh_scene(scene) -> RenderMesh:
    """Flatten a trimesh.Scene (or a single Trimesh) into a RenderMesh in the world frame."""
    import trimesh

    if isinstance(scene, trimesh.Trimesh):
        scene = trimesh.Scene(scene)
    verts, faces, attrs, vcols, fcols = [], [], [], [], []
    kinds, tex_ids, factors = [], [], []
    textures: list[np.ndarray] = []
    tex_index_of: dict[int, int] = {}  # id(PIL image) -> texture index; parts often share one
    n_vert = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue  # point clouds, lines: nothing a camera ray can hit
        v = np.asarray(geom.vertices, dtype=np.float64)
        if not np.allclose(transform, np.eye(4)):
            v = v @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(geom.faces, dtype=np.int64)
        kind, image, factor, vc, fc = _material_of(geom)
        mat_id = len(kinds)
        tex_id = -1
        if kind in (KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR):
            key = id(image)
            if key not in tex_index_of:
                tex_index_of[key] = len(textures)
                textures.append(_image_to_rgb(image))
            tex_id = tex_index_of[key]
        attr = np.zeros((len(f), 8), np.float32)
        attr[:, 7] = mat_id
        if tex_id >= 0:
            uv = np.asarray(geom.visual.uv, dtype=np.float32)
            th, tw = textures[tex_id].shape[:2]
            attr[:, :6] = uv[f].reshape(-1, 6)
            attr[:, 6] = texel_density(v, f, uv, tw, th)
        kinds.append(kind)
        tex_ids.append(tex_id)
        factors.append(factor.astype(np.float32) / 255.0)
        verts.append(v.astype(np.float32))
        faces.append((f + n_vert).astype(np.int32))
        attrs.append(attr)
        vcols.append(vc if vc is not None else np.zeros((len(v), 3), np.uint8))
        fcols.append(fc if fc is not None else np.broadcast_to(factor, (len(f), 3)).astype(np.uint8))
        n_vert += len(v)
    if not faces:
        raise ValueError("scene has no triangles")
    n_tex = len(textures)
    tex_offset = np.zeros((n_tex, MAX_MIP_LEVELS), np.int64)
    tex_width = np.ones((n_tex, MAX_MIP_LEVELS), np.int32)
    tex_height = np.ones((n_tex, MAX_MIP_LEVELS), np.int32)
    tex_levels = np.zeros(n_tex, np.int32)
    chunks, pos = [], 0
    for t, image in enumerate(textures):
        for lvl, level in enumerate(mip_pyramid(image)):
            tex_offset[t, lvl] = pos
            tex_height[t, lvl], tex_width[t, lvl] = level.shape[:2]
            chunks.append(pack_texels(level))
            pos += chunks[-1].size
            tex_levels[t] = lvl + 1
    tex_texels = np.concatenate(chunks) if chunks else np.zeros(1, np.int64)
    return RenderMesh(
        vertices=np.ascontiguousarray(np.concatenate(verts)),
        faces=np.ascontiguousarray(np.concatenate(faces)),
        vertex_colors=np.ascontiguousarray(np.concatenate(vcols)),
        face_colors=np.ascontiguousarray(np.concatenate(fcols)),
        material_kind=np.asarray(kinds, np.int32),
        material_texture=np.asarray(tex_ids, np.int32),
        material_factor=np.ascontiguousarray(np.stack(factors).astype(np.float32)),
        face_attr=np.ascontiguousarray(np.concatenate(attrs)),
        tex_texels=tex_texels,
        tex_offset=tex_offset,
        tex_width=tex_width,
        tex_height=tex_height,
        tex_levels=tex_levels,
    )


def load_render_mesh(path: str | Path) -> RenderMesh:
    """Load a glTF/GLB (or any trimesh-readable mesh) into a RenderMesh. Raises ValueError
    naming the file when it cannot be read or holds no triangles."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: mesh file not found")
    if path.name.endswith(".basis.glb"):
        raise ValueError(
            f"{path}: Basis-compressed textures (HM3D 'habitat' release) are readable by habitat-sim only; "
            "use the HM3D 'glb' release with the builtin backend, or backend='habitat'"
        )
    try:
        # process=False keeps vertex order and per-vertex UVs exactly as stored.
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ValueError(f"{path}: cannot load mesh: {exc}") from exc
    try:
        mesh = from_trimesh_scene(scene)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    log.info("%s: %d triangles, %d materials, %d textures (%.0f MB with their mip levels)", path.name,
             mesh.num_faces, len(mesh.material_kind), len(mesh.tex_levels), mesh.tex_texels.nbytes / 1e6)
    return mesh
