"""The asset layer of the ``rooms`` world: catalogs, the index cache, OBJ loading and the placement frame.

Most tests build a fake package tree in ``tmp_path`` (a SweetHome3D library zip, a jar, wallpapers) whose
numbers are worked out by hand; the ``real_*`` tests read the installed Debian packages and are skipped, with the
missing package named, where those are absent.
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.errors import ConfigError
from videomvs.synthetic import asset_loading, asset_records, assets
from videomvs.synthetic.assets import AssetsMissing, find_sources, load_index, load_model, load_texture

# ----------------------------------------------------------------------------------------------------------------
# A fake package tree

# A 2 × 4 × 2 box in SweetHome3D's frame (y up, front at z = +1); the front quad is textured, with normals.
BOX_OBJ = """# test box
mtllib box.mtl
v 0 0 -1
v 2 0 -1
v 2 4 -1
v 0 4 -1
v 0 0 1
v 2 0 1
v 2 4 1
v 0 4 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
usemtl red
f 5/1/1 6/2/1 7/3/1 8/4/1
usemtl plain
f 1 2 3 4
f 1 2 6 5
f 4 3 7 8
f 1 5 8 4
f 2 3 7 6
f -8 -7 -6
f 1 2
l 1 7
"""
BOX_MTL = """newmtl red
Kd 1 0 0
d 0.5
map_Kd tex.png
newmtl plain
Kd 0.2 0.4 0.6
map_Kd C:\\Documents\\textures\\missing.jpg
"""
# The same box modelled z up with its front at y = -1 (as Blender exports), fixed by modelRotation x → x, y → z,
# z → -y.
BOX_Z_UP_OBJ = """v 0 -1 0
v 2 -1 0
v 2 1 0
v 0 1 0
v 0 -1 4
v 2 -1 4
v 2 1 4
v 0 1 4
f 1 2 3 4
f 5 6 7 8
f 1 2 6 5
f 3 4 8 7
"""
# A flat rug whose MTL names a texture on its author's disk; its folder holds one image, the right one.
RUG_OBJ = (
    "mtllib rug.mtl\nv 0 0 0\nv 1 0 0\nv 1 0.01 1\nv 0 0.01 1\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
    "usemtl wool\nf 1/1 2/2 3/3 4/4\n"
)
CATALOG = r"""# fake catalog
id=Test#Fake
name=Fake catalog
license=Fake licence 1.0

id#1=Fake#box
name#1=Bed
tags#1=Double
category#1=Bedroom
model#1=/fake/box/box.obj
width#1=50
depth#1=30
height#1=100
elevation#1=10
dropOnTopElevation#1=40
doorOrWindow#1=false
creator#1=Blend Swap

id#2=Fake#rotated
name#2=Wardrobe
category#2=Bedroom
model#2=/fake/box2/box2.obj
modelRotation#2=1 0 0 0 0 1 0 -1 0
width#2=50
depth#2=30
height#2=100
creator#2=Blend Swap

id#3=Fake#window
name#3=Window
category#3=Doors and windows
model#3=/fake/box/box.obj
width#3=80
depth#3=30
height#3=120
elevation#3=90
doorOrWindow#3=true
doorOrWindowWallThickness#3=15
doorOrWindowWallDistance#3=3
doorOrWindowCutOutShape#3=M0,0 v1 h1 v-1 z
creator#3=Someone

id#4=Fake#lamp
name#4=Desk lamp
category#4=Lights
model#4=/fake/box/box.obj
width#4=50
depth#4=30
height#4=45
dropOnTopElevation#4=-1
lightSourceX#4=25
lightSourceY#4=5
lightSourceZ#4=40
lightSourceColor#4=#FF8000
lightSourceDiameter#4=6
creator#4=Someone

id#5=Fake#table
name#5=Caf\u00e9 \
  table
tags#5=Dining, Dinner
category#5=Living room
model#5=/fake/box/box.obj
width#5=120
depth#5=80
height#5=75
creator#5=Someone

id#7=Fake#rug
name#7=Rug
category#7=Living room
model#7=/fake/rug/rug.obj
width#7=200
depth#7=300
height#7=1
creator#7=Someone

id#6=Fake#missing
name#6=Ghost
category#6=Living room
model#6=/fake/ghost/ghost.obj
width#6=10
depth#6=10
height#6=10
"""
BLENDSWAP_LICENSE = 'Thank you for downloading "box" by Jane Doe\nReleased under\nCreative Commons Zero\n'

JAR_FURNITURE = """id#1=eTeks#cube
name#1=Box
category#1=Miscellaneous
model#1=/com/eteks/sweethome3d/io/resources/cube.obj
width#1=100
depth#1=100
height#1=100
creator#1=eTeks
"""
JAR_CUBE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 1\nusemtl white\nf 1 2 3 4\n"
JAR_TEXTURES = """id#1=eTeks#floor
name#1=Wooden floor
category#1=Floor
image#1=/com/eteks/sweethome3d/io/resources/textures/floor.jpg
width#1=42.5
height#1=20
creator#1=eTeks
"""
JAR_MATERIALS = "newmtl white\nKa 0.4 0.4 0.4\nKd 0.9 0.8 0.7\nillum 2\n"


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _jpg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _texture() -> np.ndarray:
    """A 4 × 8 BGRA texture, pure red, one transparent texel."""
    img = np.zeros((4, 8, 4), np.uint8)
    img[..., 2] = 255
    img[..., 3] = 255
    img[0, 0, 3] = 0
    return img


def make_library(folder: Path, name: str = "Fake") -> Path:
    """Write the fake ``.sh3f`` library into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.sh3f"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("PluginFurnitureCatalog.properties", CATALOG.encode("latin-1"))
        zf.writestr("fake/box/box.obj", BOX_OBJ)
        zf.writestr("fake/box/box.mtl", BOX_MTL)
        zf.writestr("fake/box/tex.png", _png(_texture()))
        zf.writestr("fake/box/BLENDSWAP_LICENSE.txt", BLENDSWAP_LICENSE)
        zf.writestr("fake/box2/box2.obj", BOX_Z_UP_OBJ)
        zf.writestr("fake/rug/rug.obj", RUG_OBJ)
        zf.writestr("fake/rug/rug.mtl", "newmtl wool\nmap_Kd /Users/someone/3D/ TEXTURES/Living room rug.jpg\n")
        zf.writestr("fake/rug/carpet.png", _png(np.full((2, 2, 3), 60, np.uint8)))
    return path


def make_jar(path: Path) -> Path:
    """Write a fake sweethome3d jar: a furniture and a texture catalog, and the default materials constant."""
    path.parent.mkdir(parents=True, exist_ok=True)
    constant = JAR_MATERIALS.encode()
    class_file = b"\xca\xfe\xba\xbe\x00\x00\x00\x34" + b"\x01" + struct.pack(">H", len(constant)) + constant + b"\x07"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("com/eteks/sweethome3d/io/DefaultFurnitureCatalog.properties", JAR_FURNITURE)
        zf.writestr("com/eteks/sweethome3d/io/resources/cube.obj", JAR_CUBE)
        zf.writestr("com/eteks/sweethome3d/io/DefaultTexturesCatalog.properties", JAR_TEXTURES)
        zf.writestr("com/eteks/sweethome3d/io/resources/textures/floor.jpg", _jpg(np.full((32, 64, 3), 90, np.uint8)))
        zf.writestr("com/eteks/sweethome3d/j3d/OBJLoader.class", class_file)
    return path


def make_photos(root: Path) -> None:
    """A plasma wallpaper in three resolutions and two gnome backgrounds (one too small to be a picture)."""
    images = root / "wallpapers/Foo/contents/images"
    images.mkdir(parents=True)
    for size in ("800x600", "1920x1080", "1080x1920", "2560x1440"):
        (images / f"{size}.jpg").write_bytes(_jpg(np.full((12, 16, 3), 200, np.uint8)))
    meta = {"KPlugin": {"Name": "Foo wallpaper", "Authors": [{"Name": "Ann Artist"}], "License": "CC-BY-SA-4.0"}}
    (root / "wallpapers/Foo/metadata.json").write_text(json.dumps(meta))
    gnome = root / "backgrounds/gnome"
    gnome.mkdir(parents=True)
    (gnome / "bar-l.png").write_bytes(_png(np.zeros((400, 600, 3), np.uint8)))
    (gnome / "tiny-l.png").write_bytes(_png(np.zeros((100, 100, 3), np.uint8)))
    (gnome / "skipped.svg").write_text("<svg/>")
    doc = root / "doc/gnome-backgrounds"
    doc.mkdir(parents=True)
    (doc / "copyright").write_text(
        "Image Authors:\n\n - bar*\n   Copyright © 2011 Bob Painter <bob@example.org>\n"
        "   Licensed under Creative Commons Attribution-ShareAlike 3.0 License.\n"
    )
    props = root / "gnome-background-properties"
    props.mkdir()
    (props / "bar.xml").write_text(
        "<wallpapers><wallpaper><name>Bar</name><filename>/usr/share/backgrounds/gnome/bar-l.png</filename>"
        "</wallpaper></wallpapers>"
    )


@pytest.fixture()
def fake_root(tmp_path: Path) -> Path:
    """``<tmp>/share`` with the fake library only (no jar, no photos)."""
    root = tmp_path / "share"
    make_library(root / "sweethome3d/furniture")
    return root


@pytest.fixture()
def no_jar(tmp_path: Path) -> Path:
    """A jar path that does not exist (no default materials)."""
    return tmp_path / "no.jar"


def fake_index(root: Path, cache: Path, jar: Path | None = None) -> assets.AssetIndex:
    return load_index(cache_dir=cache, sources=find_sources(root, jar=jar if jar else root / "no.jar"))


# ----------------------------------------------------------------------------------------------------------------
# Parsing


def test_properties_escapes_and_continuations() -> None:
    data = b"# comment\n! other\nname#1=Caf\\u00e9 \\\n   table\nkey\\=x : a\\tb\nempty=\nc=\xe9\n"
    props = assets.parse_properties(data)
    assert props["name#1"] == "Café table"
    assert props["key=x"] == "a\tb"
    assert props["empty"] == ""
    assert props["c"] == "é"  # ISO-8859-1


def test_obj_parser_formats_negative_indices_and_lines() -> None:
    obj = assets.parse_obj(BOX_OBJ)
    assert obj.v.shape == (8, 3) and obj.vt.shape == (4, 2) and obj.vn.shape == (1, 3)
    assert obj.materials == ["red", "plain"]
    assert len(obj.triangles) == 2 + 5 * 2 + 1  # quads fanned, the 2-vertex face dropped
    assert (obj.triangle_material == 0).sum() == 2
    assert obj.corners[obj.triangles[-1]].tolist() == [[0, -1, -1], [1, -1, -1], [2, -1, -1]]  # f -8 -7 -6
    assert obj.corners[obj.triangles[0]].tolist() == [[4, 0, 0], [5, 1, 0], [6, 2, 0]]
    assert sorted(obj.line_vertices.tolist()) == [0, 6]
    assert obj.mtllibs == ["box.mtl"]


def test_obj_parser_tabs_continuations_and_extra_values() -> None:
    obj = assets.parse_obj("v\t0 0 0 1.0\nv 1 0 0 0.5 0.5 0.5\nv 0 1 0\nv 1 1 0\nf 1 2 \\\n 3 4\r\nvt 0.5 0.5 0\n")
    assert obj.v.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]  # w and vertex colours dropped
    assert obj.triangles.shape == (2, 3) and obj.vt.tolist() == [[0.5, 0.5]]
    assert assets.parse_obj("# nothing\nl 1 2\n").triangles.shape == (0, 3)


def test_mtl_parser() -> None:
    mtl = assets.parse_mtl(BOX_MTL + "newmtl glass\nTr 0.75\nillum 0\nKe 1 1 1\nmap_Kd -s 1 1 1 dir/my tex.jpg\n")
    assert mtl["red"].kd == (1.0, 0.0, 0.0) and mtl["red"].opacity == 0.5 and mtl["red"].map_kd == "tex.png"
    assert mtl["glass"].opacity == 0.25 and mtl["glass"].illum == 0 and mtl["glass"].map_kd == "dir/my tex.jpg"


# ----------------------------------------------------------------------------------------------------------------
# Index of the fake tree


def test_fake_index_units_and_fields(fake_root: Path, tmp_path: Path) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    keys = [m.key for m in index.models]
    assert keys == sorted(keys)
    assert keys == ["Fake/box", "Fake/lamp", "Fake/rotated", "Fake/rug", "Fake/table", "Fake/window"]  # no ghost
    bed = index.model("Fake/box")
    assert bed.size == pytest.approx((0.5, 0.3, 1.0)) and bed.elevation == pytest.approx(0.1)
    assert bed.drop_on_top == pytest.approx(0.4) and bed.kind == "bed"
    assert bed.tags == ("Double",) and bed.library == "Fake" and bed.licence == "Fake licence 1.0"
    assert bed.creator == "Jane Doe"  # the generic "Blend Swap" replaced from BLENDSWAP_LICENSE.txt
    assert index.model("Fake/rotated").creator == "Blend Swap"  # no licence file in its folder
    assert index.model("Fake/rotated").model_rotation == (1, 0, 0, 0, 0, 1, 0, -1, 0)
    assert index.model("Fake/rotated").drop_on_top == pytest.approx(1.0)  # absent: the top
    window = index.model("Fake/window")
    assert window.kind == "window" and window.door_or_window and window.has_cut_out_shape
    assert window.wall_thickness == pytest.approx(0.5) and window.wall_distance == pytest.approx(0.1)
    assert window.wall_y_range == pytest.approx((-0.03, 0.12))
    lamp = index.model("Fake/lamp")
    assert lamp.kind == "table_lamp" and lamp.drop_on_top is None
    (source,) = lamp.light_sources
    assert source.position == pytest.approx((0.0, -0.10, 0.4))  # x from the left, y from the front, z up
    assert source.color == pytest.approx((1.0, 128 / 255, 0.0)) and source.diameter == pytest.approx(0.06)
    table = index.model("Fake/table")
    assert table.name == "Café table" and table.kind == "table"
    assert index.by_kind("bed") == [bed] and index.by_kind("door") == []
    with pytest.raises(ValueError, match="unknown furniture kind"):
        index.by_kind("spaceship")
    assert index.textures == () and index.photos == ()


def test_index_cache_is_used_rebuilt_when_corrupt_or_changed(
    fake_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    sources = find_sources(fake_root, jar=tmp_path / "no.jar")
    first = load_index(cache_dir=cache, sources=sources)
    path = assets.index_cache_path(sources, cache)
    assert path.is_file() and json.loads(path.read_text())["fingerprint"] == assets.fingerprint(sources)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left

    real_build = assets._build_index
    calls = []
    monkeypatch.setattr(assets, "_build_index", lambda s: calls.append(s) or real_build(s))
    assert load_index(cache_dir=cache, sources=sources) == first
    assert calls == []  # served from the cache

    path.write_text('{"fingerprint": [1, 2')  # corrupt: rebuilt, not a crash
    assert load_index(cache_dir=cache, sources=sources) == first and len(calls) == 1
    assert json.loads(path.read_text())["fingerprint"] == assets.fingerprint(sources)

    assert load_index(cache_dir=cache, sources=sources, rebuild=True) == first and len(calls) == 2

    library = fake_root / "sweethome3d/furniture/Fake.sh3f"
    os.utime(library, ns=(library.stat().st_atime_ns, library.stat().st_mtime_ns + 10**9))  # package upgraded
    assert load_index(cache_dir=cache, sources=sources) == first and len(calls) == 3
    assert assets.index_cache_path(sources, cache) != path


def test_index_cache_write_is_atomic(fake_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "cache"
    sources = find_sources(fake_root, jar=tmp_path / "no.jar")
    path = assets.index_cache_path(sources, cache)
    path.parent.mkdir(parents=True)
    path.write_text("old")

    def fail(src, dst):  # the process dies between writing the temporary file and renaming it
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    index = load_index(cache_dir=cache, sources=sources)  # a cache that cannot be written only costs speed
    assert len(index.models) == 6
    assert path.read_text() == "old" and [p.name for p in path.parent.iterdir()] == [path.name]


def test_missing_packages_raise_assets_missing(tmp_path: Path) -> None:
    with pytest.raises(AssetsMissing) as info:
        load_index(cache_dir=tmp_path / "cache", sources=find_sources(tmp_path))
    assert isinstance(info.value, ConfigError)  # the CLI prints it and exits with status 2
    message = str(info.value)
    for word in ("sweethome3d-furniture", "plasma-workspace-wallpapers", "gnome-backgrounds", "make venv", "apt-get"):
        assert word in message
    assert str(tmp_path / "sweethome3d/furniture") in message


def test_no_textures_or_photos_is_said_clearly(fake_root: Path, tmp_path: Path) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    assert index.textures_in("floor") == []
    with pytest.raises(AssetsMissing, match="floor textures.*jar"):
        index.require_textures("floor")
    with pytest.raises(AssetsMissing, match="plasma-workspace-wallpapers and gnome-backgrounds"):
        index.require_photos()


def test_roots_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    jar = make_jar(tmp_path / "elsewhere/sweethome3d.jar")
    monkeypatch.setenv("VIDEOMVS_ASSET_ROOT", str(tmp_path / "share"))
    monkeypatch.setenv("VIDEOMVS_SH3D_JAR", str(jar))
    sources = find_sources()
    assert sources.root == tmp_path / "share" and sources.jar == jar
    assert sources.furniture_dir == tmp_path / "share/sweethome3d/furniture"
    assert sources.wallpapers_dir == tmp_path / "share/wallpapers"
    monkeypatch.delenv("VIDEOMVS_SH3D_JAR")
    candidates = assets.jar_candidates()
    assert candidates[-1] == tmp_path / "share/sweethome3d/sweethome3d.jar"
    assert candidates[0].parts[-3:] == ("share", "sweethome3d", "sweethome3d.jar")  # <sys.prefix>/share/…
    monkeypatch.setenv("VIDEOMVS_CACHE", str(tmp_path / "c"))
    assert assets.cache_dir() == tmp_path / "c"
    monkeypatch.delenv("VIDEOMVS_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert assets.cache_dir() == tmp_path / "xdg/videomvs"


def test_jar_models_textures_and_default_materials(fake_root: Path, tmp_path: Path) -> None:
    jar = make_jar(tmp_path / "sweethome3d.jar")
    index = fake_index(fake_root, tmp_path / "cache", jar=jar)
    cube = index.model("SweetHome3D/cube")
    assert cube.licence == "GPL-2+ or CC-BY-3.0" and cube.creator == "eTeks" and cube.size == (1.0, 1.0, 1.0)
    (floor,) = index.require_textures("Floor")
    assert floor.key == "SweetHome3D/floor" and floor.category == "floor"
    assert (floor.width, floor.height) == pytest.approx((0.425, 0.2))
    image = load_texture(floor)
    assert image.dtype == np.uint8 and image.shape == (32, 64, 3) and abs(int(image.mean()) - 90) <= 2
    loaded = load_model(cube, cache_dir=tmp_path / "cache")  # the jar is the model's own archive
    (part,) = loaded.parts
    assert part.material == "white" and part.color == pytest.approx((0.9, 0.8, 0.7))  # from OBJLoader.class
    assert assets.credit(floor).kind == "texture" and assets.credit(floor).source.endswith(":" + floor.member)


def test_photos(fake_root: Path, tmp_path: Path) -> None:
    make_photos(fake_root)
    index = fake_index(fake_root, tmp_path / "cache")
    assert [p.key for p in index.photos] == ["gnome-backgrounds/bar-l", "plasma-workspace-wallpapers/Foo"]
    bar, foo = index.require_photos()
    assert foo.path.endswith("1920x1080.jpg") and foo.pixel_size == (1920, 1080)  # smallest landscape ≥ 1024
    assert (foo.name, foo.creator, foo.licence) == ("Foo wallpaper", "Ann Artist", "CC-BY-SA-4.0")
    assert foo.category == bar.category == "photo"
    assert foo.width is None and foo.member is None
    assert (bar.name, bar.creator, bar.licence) == ("Bar (light)", "Bob Painter", "CC-BY-SA-3.0")
    assert bar.pixel_size == (600, 400)
    image = load_texture(bar, max_side=300, cache_dir=tmp_path / "cache")
    assert image.shape == (200, 300, 3) and image.dtype == np.uint8
    cached = list((tmp_path / "cache/assets/photos").glob("*.png"))
    assert len(cached) == 1
    assert np.array_equal(load_texture(bar, max_side=300, cache_dir=tmp_path / "cache"), image)
    credit = assets.credit(foo)
    assert (credit.kind, credit.author, credit.licence) == ("photo", "Ann Artist", "CC-BY-SA-4.0")
    assert credit.source == foo.path


# ----------------------------------------------------------------------------------------------------------------
# Loading models (frame worked out by hand: size 0.5 × 0.3 × 1.0, OBJ box 2 × 4 × 2)


def _vertex_set(loaded: assets.LoadedModel) -> set[tuple[float, ...]]:
    return {tuple(np.round(v.astype(np.float64), 5)) for p in loaded.parts for v in p.vertices[np.unique(p.triangles)]}


def test_model_frame_scale_and_materials(fake_root: Path, tmp_path: Path, no_jar: Path) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    loaded = load_model(index.model("Fake/box"), cache_dir=tmp_path / "cache", jar=no_jar)
    lo, hi = loaded.bounds()
    assert lo == pytest.approx((-0.25, -0.15, 0.0), abs=1e-6) and hi == pytest.approx((0.25, 0.15, 1.0), abs=1e-6)
    red, plain = loaded.parts
    # (x, y, z)_sh3d → (0.25 (x − 1), −0.15 z, 0.25 y): the front face z = +1 lands at y = −0.15.
    assert red.vertices[red.triangles].reshape(-1, 3)[:, 1] == pytest.approx(-0.15)
    assert {tuple(np.round(v.astype(np.float64), 5)) for v in red.vertices} == {
        (-0.25, -0.15, 0.0), (0.25, -0.15, 0.0), (0.25, -0.15, 1.0), (-0.25, -0.15, 1.0)
    }  # fmt: skip
    assert red.normals is not None and red.normals == pytest.approx(np.tile([0.0, -1.0, 0.0], (4, 1)))
    assert red.uv is not None and red.uv.dtype == np.float32 and red.uv.shape == (4, 2)
    assert red.texture is not None and red.texture.shape == (4, 8, 3) and red.texture.dtype == np.uint8
    assert (red.texture[..., 0] == 255).all() and (red.texture[..., 1:] == 0).all()  # RGB order
    assert red.alpha is not None and red.alpha[0, 0] == 0 and red.alpha[1, 1] == 255
    assert red.color == (1.0, 0.0, 0.0) and red.opacity == 0.5 and red.texture_name == "fake/box/tex.png"
    assert plain.texture is None and plain.uv is None and plain.normals is None  # missing texture → Kd colour
    assert plain.color == pytest.approx((0.2, 0.4, 0.6)) and len(plain.triangles) == 11
    assert loaded.missing_textures == ("C:\\Documents\\textures\\missing.jpg",)
    assert loaded.n_triangles == 13
    for p in loaded.parts:
        assert p.vertices.dtype == np.float32 and p.triangles.dtype == np.int32
        assert not p.vertices.flags.writeable  # shared between placed copies
    assert (-0.25, 0.15, 0.0) in _vertex_set(loaded)  # OBJ (0, 0, -1): left, back, bottom


def test_model_rotation_gives_the_same_placement(fake_root: Path, tmp_path: Path, no_jar: Path) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    plain = load_model(index.model("Fake/box"), cache_dir=tmp_path / "cache", jar=no_jar)
    rotated = load_model(index.model("Fake/rotated"), cache_dir=tmp_path / "cache", jar=no_jar)
    assert _vertex_set(rotated) == _vertex_set(plain)
    lo, hi = rotated.bounds()
    assert lo == pytest.approx((-0.25, -0.15, 0.0), abs=1e-6) and hi == pytest.approx((0.25, 0.15, 1.0), abs=1e-6)
    (part,) = rotated.parts
    front = part.vertices[np.isclose(part.vertices[:, 1], -0.15)]  # OBJ y = -1 (Blender's front)
    assert len(front) == 4


def test_broken_texture_path_falls_back_to_the_only_image(fake_root: Path, tmp_path: Path, no_jar: Path) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    assert index.model("Fake/rug").kind == "rug"
    loaded = load_model(index.model("Fake/rug"), cache_dir=tmp_path / "cache", jar=no_jar)
    (part,) = loaded.parts
    assert part.texture_name == "fake/rug/carpet.png" and loaded.missing_textures == ()
    assert part.texture is not None and (part.texture == 60).all() and part.uv is not None


def test_placement_transform_is_a_proper_rotation() -> None:
    points = np.array([[0.0, 0.0, -1.0], [2.0, 4.0, 1.0]])
    A, b = assets.placement_transform(points, (0.5, 0.3, 1.0), None)
    assert np.linalg.det(A) > 0
    assert (points @ A.T + b) == pytest.approx(np.array([[-0.25, 0.15, 0.0], [0.25, -0.15, 1.0]]))


def test_model_npz_cache(fake_root: Path, tmp_path: Path, no_jar: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    index = fake_index(fake_root, tmp_path / "cache")
    model = index.model("Fake/box")
    first = load_model(model, cache_dir=tmp_path / "cache", jar=no_jar)
    files = list((tmp_path / "cache/assets/models/Fake").glob("*.npz"))
    assert len(files) == 1
    assert load_model(model, cache_dir=tmp_path / "cache", jar=no_jar) is first  # in-process cache
    asset_loading._memory_cache.clear()

    def no_parse(*args, **kwargs):
        raise AssertionError("the .npz cache was not used")

    monkeypatch.setattr(asset_loading, "_parse_model", no_parse)
    again = load_model(model, cache_dir=tmp_path / "cache", jar=no_jar)
    assert again is not first and again.missing_textures == first.missing_textures
    for a, b in zip(again.parts, first.parts):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
        assert (a.uv is None) == (b.uv is None) and (a.texture is None) == (b.texture is None)
        assert (a.color, a.opacity, a.material, a.texture_name) == (b.color, b.opacity, b.material, b.texture_name)
    monkeypatch.undo()
    asset_loading._memory_cache.clear()
    files[0].write_bytes(b"corrupt")
    assert load_model(model, cache_dir=tmp_path / "cache", jar=no_jar).n_triangles == 13  # re-parsed


def test_credit_of_a_model(fake_root: Path, tmp_path: Path) -> None:
    model = fake_index(fake_root, tmp_path / "cache").model("Fake/box")
    credit = assets.credit(model)
    assert (credit.kind, credit.name, credit.library, credit.author) == ("model", "Bed", "Fake", "Jane Doe")
    assert credit.licence == "Fake licence 1.0" and credit.source.endswith("Fake.sh3f:fake/box/box.obj")
    assert len(list(assets.iter_credits([model, model]))) == 1


@pytest.mark.parametrize(
    ("name", "category", "tags", "size", "elevation", "door", "kind"),
    [
        ("Bedside table", "Bedroom", ("Nightstand",), (0.4, 0.4, 0.5), 0.0, False, "dresser"),
        ("Coffee table", "Living room", (), (1.2, 0.6, 0.45), 0.0, False, "coffee_table"),
        ("Upper cabinet", "Kitchen", ("Cupboard",), (0.6, 0.4, 0.7), 1.45, False, "kitchen_upper"),
        ("Refrigerator", "Kitchen", ("Freezer",), (0.9, 0.9, 1.7), 0.0, False, "kitchen_tall"),
        ("Lower cabinet", "Kitchen", ("Cupboard",), (0.6, 0.6, 0.88), 0.0, False, "kitchen_lower"),
        ("Coffee cup", "Kitchen", ("Food",), (0.1, 0.1, 0.04), 0.0, False, "small"),
        ("Pendant lamp", "Lights", (), (0.6, 0.6, 0.8), 1.7, False, "ceiling_lamp"),
        ("Floor uplight", "Lights", (), (0.33, 0.33, 1.81), 0.0, False, "lamp"),
        ("Open door", "Doors and windows", (), (0.9, 0.7, 2.1), 0.0, True, "door"),
        ("Garage door", "Doors and windows", (), (2.5, 0.25, 2.05), 0.0, True, "other"),
        ("Wall flat TV", "Living room", ("Television",), (1.0, 0.1, 0.66), 1.0, False, "wall_decor"),
        ("Sofa", "Exterior", ("Couch",), (1.5, 0.8, 0.8), 0.0, False, "other"),
        ("Dustbin", "Office", ("Trash",), (0.23, 0.23, 0.35), 0.0, False, "other"),
        ("Yucca", "Living room", ("Plant",), (1.0, 1.0, 1.8), 0.0, False, "plant"),
        ("Oriental rug", "Living room", ("Carpet",), (1.8, 2.5, 0.02), 0.0, False, "rug"),
    ],
)
def test_classify(name, category, tags, size, elevation, door, kind) -> None:
    assert assets.classify(name, category, tags, size, elevation, door) == kind


# ----------------------------------------------------------------------------------------------------------------
# The installed packages

REAL = find_sources(root=os.environ.get("VIDEOMVS_ASSET_ROOT") or "/usr/share")
real_furniture = pytest.mark.skipif(
    not assets._libraries(REAL), reason=f"Debian package sweethome3d-furniture is not installed ({REAL.furniture_dir})"
)
real_jar = pytest.mark.skipif(
    REAL.jar is None, reason="the sweethome3d jar is missing (`make venv` puts it in .venv/share/sweethome3d/)"
)
real_photos = pytest.mark.skipif(
    not (REAL.wallpapers_dir.is_dir() or REAL.backgrounds_dir.is_dir()),
    reason="Debian packages plasma-workspace-wallpapers and gnome-backgrounds are not installed",
)


@pytest.fixture(scope="module")
def real_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("asset-cache")


@pytest.fixture(scope="module")
def real_index(real_cache: Path) -> assets.AssetIndex:
    return load_index(cache_dir=real_cache, sources=REAL)


@real_furniture
def test_real_index_sizes_and_kinds(real_index: assets.AssetIndex) -> None:
    index = real_index
    assert len(index.models) > 700
    assert len({m.key for m in index.models}) == len(index.models)
    assert [m.key for m in index.models] == sorted(m.key for m in index.models)
    for m in index.models:
        assert 0 < min(m.size) and max(m.size) < 25, m.key  # metres, not centimetres
        assert m.kind in assets.KINDS and m.library in asset_records.LIBRARY_LICENCES
    beds = [m for m in index.by_kind("bed") if not any(w in m.name.lower() for w in ("crib", "baby", "child"))]
    for bed in beds:
        assert 1.5 <= max(bed.width, bed.depth) <= 2.7, bed.key
    for table in index.by_kind("table"):
        assert 0.6 <= table.height <= 1.1, table.key
    for chair in index.by_kind("chair"):
        assert 0.4 <= chair.height <= 1.3, chair.key
    counts = {k: len(index.by_kind(k)) for k in assets.KINDS}
    for kind in ("bed", "sofa", "armchair", "table", "chair", "shelf", "plant", "window", "door", "dresser",
                 "desk", "kitchen_lower", "kitchen_upper", "table_lamp", "ceiling_lamp", "rug", "wall_decor",
                 "bathroom", "wardrobe"):  # fmt: skip
        assert counts[kind] >= 3, (kind, counts)
    assert counts["lamp"] >= 1 and counts["lamp"] + counts["table_lamp"] + counts["ceiling_lamp"] >= 10
    assert counts["small"] >= 20
    for m in index.by_kind("small"):
        assert max(m.size) <= 1.25, m.key


@real_furniture
def test_real_index_cached(real_index: assets.AssetIndex, real_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(assets, "_build_index", lambda s: pytest.fail("rebuilt although nothing changed"))
    assert load_index(cache_dir=real_cache, sources=REAL) == real_index


@real_furniture
def test_real_credits_carry_the_library_licence(real_index: assets.AssetIndex) -> None:
    expected = {
        "BlendSwap-CC-0": "CC0",
        "BlendSwap-CC-BY": "CC-BY-3.0",
        "Scopia": "CC-BY-3.0",
        "KatorLegaz": "CC-BY-3.0-USA",
        "Reallusion": "CC-BY-3.0-USA",
        "SweetHome3D": "GPL-2+ or CC-BY-3.0",
    }
    seen = set()
    for m in real_index.models:
        credit = assets.credit(m)
        assert credit.licence == expected[m.library] and credit.author and credit.kind == "model"
        seen.add(m.library)
    assert {"BlendSwap-CC-0", "BlendSwap-CC-BY", "KatorLegaz", "Reallusion", "Scopia"} <= seen
    bed = real_index.model("BlendSwap-CC-0/bed1")  # catalog creator "Blend Swap": the licence file says "anonymous"
    assert bed.creator == "Blend Swap"
    assert real_index.model("BlendSwap-CC-0/armchair").creator == "Absfrm"


@real_furniture
@pytest.mark.parametrize("key", ["Scopia/chair", "Scopia/armchair1", "BlendSwap-CC-0/armchair", "Scopia/bed1"])
def test_real_model_fills_its_box_with_the_back_at_plus_y(real_index, real_cache, key) -> None:
    model = real_index.model(key)  # Scopia/chair and Scopia/armchair1 have a modelRotation
    loaded = load_model(model, cache_dir=real_cache)
    lo, hi = loaded.bounds()
    w, d, h = model.size
    assert lo == pytest.approx((-w / 2, -d / 2, 0.0), abs=1e-4) and hi == pytest.approx((w / 2, d / 2, h), abs=1e-4)
    points = np.concatenate([p.vertices for p in loaded.parts])
    top = points[points[:, 2] > 0.8 * h]
    assert top[:, 1].mean() > 0.2 * d  # the backrest / headboard is at the back (+y): the front faces −y
    assert any(p.texture is not None for p in loaded.parts) or key != "Scopia/bed1"


@real_furniture
def test_real_model_with_missing_textures_falls_back_to_colour(real_index, real_cache) -> None:
    loaded = load_model(real_index.model("BlendSwap-CC-0/bed2"), cache_dir=real_cache)
    assert loaded.missing_textures and all(p.texture is None for p in loaded.parts) and loaded.n_triangles > 1000


@real_jar
def test_real_jar_textures(real_cache) -> None:
    index = load_index(cache_dir=real_cache, sources=REAL)
    floors, walls = index.require_textures("floor"), index.require_textures("wall")
    assert len(floors) >= 5 and len(walls) >= 5
    image = load_texture(floors[0], max_side=128)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3 and max(image.shape[:2]) <= 128
    assert all(0.05 < t.width < 1.5 for t in floors + walls)


@real_photos
def test_real_photos(real_cache) -> None:
    index = load_index(cache_dir=real_cache, sources=REAL)
    photos = index.require_photos()
    assert all(p.creator and p.licence for p in photos)
    image = load_texture(photos[-1], max_side=256, cache_dir=real_cache)
    assert image.dtype == np.uint8 and image.shape[2] == 3 and max(image.shape[:2]) == 256
