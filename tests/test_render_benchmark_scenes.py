"""The meshes benchmarks/render.py measures on: the subdivided scene must be the source's surface
(same area and extent, no texture) at the asked triangle count, so its speed figures are about the
geometry issue 12 names and not another one."""
import numpy as np
import pytest
import trimesh

# imported as benchmarks.render (a namespace package from the repository root): putting
# benchmarks/ itself on sys.path would shadow the datagen package with benchmarks/datagen.py,
# in this process and in every spawned worker of later tests (they inherit sys.path)
from benchmarks.render import build_subdivided_scene
from datagen.sim.render_mesh import KIND_FACE_COLOR, load_render_mesh


def test_subdivided_scene_is_the_source_surface_at_the_asked_size(tmp_path):
    # an L-shaped room: walls of different lengths, so edges are split unevenly
    room = trimesh.util.concatenate([trimesh.creation.box([4.0, 3.0, 0.1]),
                                     trimesh.creation.box([0.1, 3.0, 6.0]).apply_translation([2.0, 0, 3.0])])
    source = tmp_path / "room.glb"
    trimesh.Scene(room).export(str(source))
    out = tmp_path / "sub.glb"
    n = build_subdivided_scene(source, out, 20_000)
    assert 20_000 <= n <= 26_000  # splitting goes in steps
    mesh = load_render_mesh(out)
    assert mesh.num_faces == n
    assert set(mesh.material_kind.tolist()) == {KIND_FACE_COLOR}  # untextured
    sub = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    # the glb is Y-up as written: compare with the source as load_render_mesh reads it
    ref = load_render_mesh(source)
    ref_mesh = trimesh.Trimesh(ref.vertices, ref.faces, process=False)
    assert sub.area == pytest.approx(ref_mesh.area, rel=1e-5)
    np.testing.assert_allclose(sub.bounds, ref_mesh.bounds, atol=1e-5)
    # every new vertex lies on the source surface
    _, dist, _ = trimesh.proximity.closest_point(ref_mesh, mesh.vertices[::97].astype(np.float64))
    assert dist.max() < 1e-5
