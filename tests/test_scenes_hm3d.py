"""HM3D reader and region lookup on a fake HM3D tree built from procedural scenes, with broken
scenes that must be reported naming the bad file."""
import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from datagen.scenes.hm3d import (CONFIG_ANNOTATED, CONFIG_BASIS, HM3DError, check_glb, discover, scan_split,
                                 write_scene_folder)
from datagen.scenes.procedural import generate
from datagen.scenes.semantic import RegionLookup, SemanticError, parse_semantic_txt


# Its module-scoped fixture is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("scenes_hm3d")


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """root/minival with: 2 annotated scenes, 1 without semantics, 1 basis-only, 1 missing glb,
    1 with a corrupt semantic.txt line, 1 truncated glb, 1 with half a semantic pair, 1 odd folder."""
    base = tmp_path_factory.mktemp("hm3d")
    procs = [generate(s, base / "proc", preset="apartment", texture_size=32, furniture=False) for s in range(3)]
    root = base / "hm3d"
    split = root / "minival"
    good1 = write_scene_folder(procs[0], root, "minival", 1, "abcDEF12345")
    good2 = write_scene_folder(procs[1], root, "minival", 2)
    plain = write_scene_folder(procs[2], root, "minival", 3, "plainScene1")
    for suffix in (".semantic.glb", ".semantic.txt"):
        (plain / f"plainScene1{suffix}").unlink()
    basis = write_scene_folder(procs[2], root, "minival", 4, "basisOnly01")
    (basis / "basisOnly01.glb").rename(basis / "basisOnly01.basis.glb")
    (basis / "basisOnly01.basis.navmesh").write_bytes(b"NAVMESH-PLACEHOLDER")
    nomesh = write_scene_folder(procs[2], root, "minival", 5, "noMeshHere1")
    (nomesh / "noMeshHere1.glb").unlink()
    badtxt = write_scene_folder(procs[2], root, "minival", 6, "badSemantic")
    with open(badtxt / "badSemantic.semantic.txt", "a") as f:
        f.write('99,ZZZZZZ,"chair",1\n')
    trunc = write_scene_folder(procs[2], root, "minival", 7, "truncatedGl")
    data = (trunc / "truncatedGl.glb").read_bytes()
    (trunc / "truncatedGl.glb").write_bytes(data[: len(data) // 2])
    half = write_scene_folder(procs[2], root, "minival", 8, "halfSemanti")
    (half / "halfSemanti.semantic.glb").unlink()
    (half / "halfSemanti.basis.navmesh").write_bytes(b"")
    (split / "README").mkdir()
    (split / CONFIG_BASIS).write_text("{}")
    (split / CONFIG_ANNOTATED).write_text("{}")
    return dict(root=root, procs=procs, good1=good1, good2=good2)


def test_scan_reports_found_and_skipped(tree):
    rep = scan_split(tree["root"], "minival")
    ids = [s.scene_id for s in rep.scenes]
    assert ids[:1] == ["abcDEF12345"] and {"plainScene1", "basisOnly01", "halfSemanti"} <= set(ids) and len(ids) == 5
    skipped = dict(rep.skipped)
    split = tree["root"] / "minival"
    assert "noMeshHere1.glb" in skipped[str(split / "00005-noMeshHere1")]
    bad = skipped[str(split / "00006-badSemantic")]
    assert "badSemantic.semantic.txt" in bad and ":" in bad and "ZZZZZZ" in bad
    assert "truncatedGl.glb" in skipped[str(split / "00007-truncatedGl")]
    assert "README" in skipped[str(split / "README")]
    warn = dict(rep.warnings)
    assert any(k.endswith("halfSemanti.semantic.glb") for k in warn)
    assert "empty navmesh" in warn[str(split / "00008-halfSemanti" / "halfSemanti.basis.navmesh")]
    assert "5 scenes (3 annotated), 4 skipped" in rep.summary()


def test_scene_descriptions(tree):
    scenes = {s.scene_id: s for s in discover(tree["root"], "minival")}
    a = scenes["abcDEF12345"]
    assert a.mesh_path == tree["good1"] / "abcDEF12345.glb"
    assert a.semantic_txt_path.name == "abcDEF12345.semantic.txt" and a.semantic_mesh_path.is_file()
    assert a.scene_dataset_config.name == CONFIG_ANNOTATED and a.navmesh_path is None
    assert a.category == "apartment" and a.metadata["floors"] == 1 and a.metadata["index"] == 1
    assert a.metadata["regions"] == len(json.loads(open(a.metadata["rooms_json"]).read())["rooms"])
    p = scenes["plainScene1"]
    assert p.semantic_txt_path is None and p.scene_dataset_config.name == CONFIG_BASIS
    b = scenes["basisOnly01"]
    assert b.mesh_path.name == "basisOnly01.basis.glb" and b.metadata["glb_path"] is None
    assert b.navmesh_path.name == "basisOnly01.basis.navmesh"
    assert scenes["halfSemanti"].semantic_mesh_path is None and scenes["halfSemanti"].navmesh_path is None
    # filters
    good2 = tree["good2"].name.split("-", 1)[1]
    assert len(good2) == 11 and good2 in scenes
    assert {s.scene_id for s in discover(tree["root"], "minival", semantic_only=True)} == {"abcDEF12345", good2, "basisOnly01"}
    rep = scan_split(tree["root"], "minival", require_glb=True)
    assert "basisOnly01" not in {s.scene_id for s in rep.scenes}
    assert any("basisOnly01.glb" in r for _, r in rep.skipped)
    with pytest.raises(HM3DError, match="val"):
        scan_split(tree["root"], "val")


def test_region_lookup_on_discovered_scene(tree):
    scene = {s.scene_id: s for s in discover(tree["root"], "minival")}["abcDEF12345"]
    rl = RegionLookup.from_scene(scene)
    doc = json.loads(open(scene.metadata["rooms_json"]).read())
    assert rl.regions() == sorted(r["region_id"] for r in doc["rooms"])
    for r in doc["rooms"]:
        x0, z0, x1, z1 = r["floor_rects"][0]
        # corners and centre of each room, at camera height: the floor below decides
        for fx, fz in ((0.5, 0.5), (0.1, 0.1), (0.9, 0.9), (0.1, 0.9)):
            p = [x0 + fx * (x1 - x0), r["y_floor"] + 1.4, z0 + fz * (z1 - z0)]
            assert rl.region_of(p) == r["region_id"], (r["name"], p)
    # outside the building: nearest annotated surface within the radius, else unknown
    x0, z0, x1, z1 = doc["rooms"][1]["floor_rects"][0]
    beside = [x0 - 0.4 if x0 < 0.5 else x1 + 0.4, 1.0, (z0 + z1) / 2]
    assert rl.region_of(beside) >= 0
    assert rl.region_of([500.0, 1.0, 500.0]) == -1
    with pytest.raises(SemanticError, match="no semantic"):
        RegionLookup.from_scene({s.scene_id: s for s in discover(tree["root"], "minival")}["plainScene1"])


@pytest.mark.parametrize("semantic_only,backend", [(True, "builtin"), (False, "builtin"), (False, "habitat")])
def test_run_scene_list_from_hm3d(tree, semantic_only, backend):
    """The generator's scene list: annotated scenes only when asked, .glb only for the builtin
    renderer, unreadable scenes kept with their problem (the run records them as skipped), sorted
    by scene id, indexed in that order."""
    from datagen.config import DatagenConfig
    from datagen.sources import list_scenes

    cfg = DatagenConfig(out="/tmp/unused")
    cfg.scenes.source, cfg.scenes.root, cfg.scenes.split = "hm3d", str(tree["root"]), "minival"
    cfg.scenes.semantic_only, cfg.sim.backend = semantic_only, backend
    entries = list_scenes(cfg)
    good = {tree["good1"].name.split("-", 1)[1], tree["good2"].name.split("-", 1)[1]}
    expected = set(good) if semantic_only else good | {"plainScene1", "halfSemanti"}
    if backend == "habitat" and not semantic_only:
        expected.add("basisOnly01")
    usable = [e for e in entries if e.problem is None]
    broken = {e.key: e.problem for e in entries if e.problem is not None}
    assert [e.key for e in usable] == sorted(expected)
    assert set(broken) == {"noMeshHere1", "badSemantic", "truncatedGl"}
    assert "noMeshHere1.glb" in broken["noMeshHere1"] and "ZZZZZZ" in broken["badSemantic"]
    assert [e.key for e in entries] == sorted(e.key for e in entries)
    assert [e.index for e in entries] == list(range(len(entries)))
    assert all(e.description.scene_id == e.key for e in usable)
    assert all(e.description.semantic_txt_path is not None for e in usable) or not semantic_only


def test_textured_semantic_mesh(tmp_path):
    """A semantic GLB coloured through a texture (as some HM3D releases): colours read at UVs."""
    tex = np.full((2, 2, 3), 77, np.uint8)  # unannotated grey elsewhere
    tex[0, 0] = (10, 200, 30)  # top-left texel (v near 1): object 1
    tex[1, 1] = (200, 10, 90)  # bottom-right texel (v near 0): object 2
    buf = io.BytesIO()
    Image.fromarray(tex).save(buf, format="PNG")
    img = Image.open(io.BytesIO(buf.getvalue()))
    # two floor quads at y=0: x in [0,1] (uv (0.25, 0.75)) and x in [1,2] (uv (0.75, 0.25))
    v = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 1], [2, 0, 1], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    uv = np.array([[0.25, 0.75]] * 4 + [[0.75, 0.25]] * 4)
    mesh = trimesh.Trimesh(v, f, process=False, visual=trimesh.visual.TextureVisuals(
        uv=uv, material=trimesh.visual.material.PBRMaterial(baseColorTexture=img)))
    glb = tmp_path / "t.semantic.glb"
    glb.write_bytes(trimesh.Scene(mesh).export(file_type="glb"))
    txt = tmp_path / "t.semantic.txt"
    txt.write_text('HM3D Semantic Annotations\n1,0AC81E,"floor",4\n2,C80A5A,"rug, round",7\n')
    check_glb(glb)
    rl = RegionLookup.from_files(glb, txt)
    assert rl.region_of([0.5, 1.0, 0.5]) == 4 and rl.region_of([1.5, 1.0, 0.5]) == 7
    assert [o.category for o in parse_semantic_txt(txt)] == ["floor", "rug, round"]


@pytest.mark.parametrize("body, msg", [
    ('1,FF0000,"wall",1\n2,00FF00,"floor"\n', ":3: expected 4 fields"),
    ('1,FF0000,"wall",one\n', ":2: object id and region id must be integers"),
    ('1,FF00,"wall",1\n', ":2: colour must be 6 hex digits"),
    ('1,FF0000,"wall",1\n1,00FF00,"floor",1\n', ":3: duplicate object id 1"),
    ('', "no objects"),
])
def test_semantic_txt_errors_name_file_and_line(tmp_path, body, msg):
    p = tmp_path / "x.semantic.txt"
    p.write_text("HM3D Semantic Annotations\n" + body)
    with pytest.raises(SemanticError) as e:
        parse_semantic_txt(p)
    assert str(p) in str(e.value) and msg in str(e.value)


def test_check_glb_rejects_non_glb(tmp_path):
    p = tmp_path / "a.glb"
    p.write_bytes(b"PK\x03\x04not a glb at all")
    with pytest.raises(HM3DError, match="a.glb.*bad magic"):
        check_glb(p)
    with pytest.raises(SemanticError, match="not found"):
        parse_semantic_txt(tmp_path / "missing.semantic.txt")


@pytest.mark.slow
def test_semantic_format_does_not_import_the_hm3d_reader():
    """The semantic format (parser + region lookup) stands alone; the HM3D reader builds on it."""
    import ast
    import subprocess
    import sys

    import datagen.scenes.semantic as semantic

    tree = ast.parse(Path(semantic.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module} | \
        {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m.split(".")[-1] == "hm3d" for m in imported), imported
    code = "import sys, datagen.scenes.semantic; sys.exit('datagen.scenes.hm3d' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
