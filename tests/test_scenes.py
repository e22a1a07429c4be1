"""Scenes, procedural scenes and the scene catalogue."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from simt_raycast import catalogue
from simt_raycast.catalogue import CATALOGUE, list_scenes, load_scene, scene_dir
from simt_raycast.procedural import BUILTIN_SCENES, builtin_scene
from simt_raycast.scenes import Camera, Scene, SceneError, load_mesh

SCENES = scene_dir()
needs_scene_dir = pytest.mark.skipif(
    SCENES is None,
    reason="scene folder not found: set SIMT_RAYCAST_SCENES or provide <repo>/../shared/scenes",
)

CAM = Camera(eye=(0, 0, -5), target=(0, 0, 0), up=(0, 1, 0), fov_deg=45)


# --- Camera and Scene validation -------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(eye=(0, 0, 0), target=(0, 0, 0)), "target"),
        (dict(up=(0, 0, 3)), "parallel"),
        (dict(up=(0, 0, 0)), "up"),
        (dict(fov_deg=0.0), "fov_deg"),
        (dict(fov_deg=180.0), "fov_deg"),
        (dict(eye=(0, float("nan"), 0)), "eye"),
        (dict(target=(1, 2)), "target"),
    ],
)
def test_camera_rejects_bad_values(kwargs, field):
    args = dict(eye=(0, 0, -5), target=(0, 0, 0), up=(0, 1, 0), fov_deg=45)
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        Camera(**args)


def test_camera_basis_is_orthonormal_and_right_handed():
    f, r, u = Camera((1, 2, 3), (4, -1, 0), (0, 1, 0), 60).basis()
    m = np.stack([r, u, -f])
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)
    assert u[1] > 0


def test_scene_validation():
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=np.float32)
    with pytest.raises(SceneError, match="no triangles"):
        Scene("s", np.zeros((0, 3, 3), np.float32), "x", CAM, 1.0)
    with pytest.raises(SceneError, match=r"shape \(n, 3, 3\)"):
        Scene("s", np.zeros((2, 3), np.float32), "x", CAM, 1.0)
    bad = np.concatenate([tri, tri])
    bad[1, 2, 0] = np.inf
    with pytest.raises(SceneError, match="1 triangles have non-finite vertices .first is triangle 1"):
        Scene("s", bad, "x", CAM, 1.0)
    with pytest.raises(SceneError, match="ao_length"):
        Scene("s", tri, "x", CAM, 0.0)
    s = Scene("s", tri.astype(np.float64), "x", CAM, 1.0)
    assert s.triangles.dtype == np.float32 and s.triangles.flags.c_contiguous
    assert not s.triangles.flags.writeable
    lo, hi = s.bounds
    np.testing.assert_array_equal(lo, [0, 0, 0])
    np.testing.assert_array_equal(hi, [1, 1, 0])
    assert s.diagonal == pytest.approx(np.sqrt(2))


# --- built-in scenes -------------------------------------------------------------------


def test_builtin_scene_sizes():
    bumpy = builtin_scene("bumpy")
    interior = builtin_scene("interior")
    assert 4400 <= bumpy.n_triangles <= 4800
    assert 30_000 <= interior.n_triangles <= 60_000
    for s in (bumpy, interior):
        assert s.source == f"builtin:{s.name}"
        assert s.n_degenerate == 0
        assert 0 < s.ao_length < s.diagonal


def test_builtin_scenes_are_deterministic():
    for name in BUILTIN_SCENES:
        a, b = builtin_scene(name), builtin_scene(name)
        assert a is not b
        assert a.sha256 == b.sha256
        assert a.camera == b.camera
    assert builtin_scene("bumpy").sha256 != builtin_scene("interior").sha256


def test_interior_camera_is_inside_a_closed_room():
    """Primary rays and their diffuse bounces nearly all hit geometry."""
    from simt_raycast.rays import make_rays
    from simt_raycast.reference import reference_for

    scene = load_scene("interior")
    lo, hi = scene.bounds
    assert np.all(np.asarray(scene.camera.eye) > lo) and np.all(np.asarray(scene.camera.eye) < hi)
    ref = reference_for(scene)
    prim = make_rays(scene, "primary", 64, 48)
    assert ref.intersect(prim).n_hits / prim.n > 0.95
    bounce = make_rays(scene, "bounce1", 64, 48)
    assert ref.intersect(bounce).n_hits / bounce.n > 0.95


def test_unknown_builtin():
    with pytest.raises(SceneError, match="bumpy, interior"):
        builtin_scene("nope")


# --- load_mesh: bad input --------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(SceneError, match="mesh file not found"):
        load_mesh(tmp_path / "absent.ply")


@pytest.mark.parametrize("name, text, message", [
    ("garbage.ply", "this is not a ply header\nend\n",
     "garbage.ply: not a PLY mesh: it does not start with the 'ply' line"),
    ("mesh.xyz", "0 0 0\n", "unsupported mesh file extension '.xyz'"),
    ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "contains no triangles"),
    ("nan.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 0 0\nf 1 2 3\nf 1 2 4\n",
     "1 triangles have non-finite vertices .first is triangle 1"),
], ids=["garbage-ply", "unknown-extension", "no-triangles", "nan-vertices"])
def test_refused_mesh_file(tmp_path, name, text, message):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(SceneError, match=message):
        load_mesh(p)


def test_truncated_binary_ply(tmp_path):
    p = tmp_path / "box.ply"
    trimesh.creation.icosphere(subdivisions=2).export(p, encoding="binary")
    data = p.read_bytes()
    assert load_mesh(p).n_triangles == 320
    p.write_bytes(data[: len(data) - 200])
    with pytest.raises(SceneError, match="box.ply: not a PLY mesh, or a damaged one"):
        load_mesh(p)


def test_degenerate_triangles_are_kept_and_counted(tmp_path):
    p = tmp_path / "deg.obj"
    p.write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\n"
        "f 1 2 3\n"  # proper
        "f 1 2 4\n"  # collinear
        "f 1 3 3\n"  # repeated vertex
        "f 2 3 1\n"  # proper
    )
    s = load_mesh(p)
    assert s.n_triangles == 4
    np.testing.assert_array_equal(s.degenerate, [False, True, True, False])
    assert s.n_degenerate == 2


# --- load_mesh: round trips ------------------------------------------------------------


def _soup(n=40, seed=1):
    """Disjoint triangles with coordinates exact in float32 and in decimal text."""
    rng = np.random.default_rng(seed)
    tris = rng.integers(-64, 64, size=(n, 3, 3)) / 8.0
    return tris


@pytest.mark.parametrize("ext", ["obj", "stl", "glb", "ply"])
def test_round_trip_preserves_triangle_order(tmp_path, ext):
    tris = _soup()
    mesh = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(tris.shape[0] * 3).reshape(-1, 3), process=False)
    p = tmp_path / f"soup.{ext}"
    mesh.export(p)
    s = load_mesh(p)
    assert s.name == "soup"
    np.testing.assert_array_equal(s.triangles, tris.astype(np.float32))
    assert s.ao_length == pytest.approx(0.1 * s.diagonal)


def test_multi_geometry_glb_is_concatenated_in_file_order(tmp_path):
    sc = trimesh.Scene()
    for i, name in enumerate(["zeta", "alpha", "mid", "beta"]):
        box = trimesh.creation.box(extents=(1, 1, 1))
        box.apply_translation((3.0 * i, 0, 0))
        sc.add_geometry(box, geom_name=name, node_name=f"node_{name}")
    p = tmp_path / "multi.glb"
    sc.export(p)
    s = load_mesh(p)
    assert s.n_triangles == 48
    centers = s.triangles.mean(axis=1)[:, 0].reshape(4, 12).mean(axis=1)
    np.testing.assert_allclose(centers, [0.0, 3.0, 6.0, 9.0], atol=1e-5)


def test_default_camera_sees_the_mesh(tmp_path):
    from simt_raycast.rays import primary_rays
    from simt_raycast.reference import EmbreeReference

    p = tmp_path / "ico.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=2.0).apply_translation((10, -3, 4)).export(p)
    s = load_mesh(p)
    rays = primary_rays(s.camera, 32, 32)
    frac = EmbreeReference(s).intersect(rays).n_hits / rays.n
    assert 0.2 < frac < 0.9  # the whole object is in view, not cut off and not a dot


# --- catalogue -------------------------------------------------------------------------


def test_scene_dir_env_var(monkeypatch, tmp_path):
    monkeypatch.setenv(catalogue.SCENES_ENV_VAR, str(tmp_path / "nowhere"))
    assert scene_dir() is None
    assert list_scenes() == list(BUILTIN_SCENES)
    with pytest.raises(SceneError, match="SIMT_RAYCAST_SCENES=.*nowhere"):
        load_scene("teapot")
    monkeypatch.setenv(catalogue.SCENES_ENV_VAR, str(tmp_path))
    assert scene_dir() == tmp_path


def test_catalogued_name_with_wrong_file_is_rejected(monkeypatch, tmp_path):
    trimesh.creation.box().export(tmp_path / "teapot.ply")
    monkeypatch.setenv(catalogue.SCENES_ENV_VAR, str(tmp_path))
    assert "teapot" in list_scenes() and "sponza" not in list_scenes()
    # the folder publishes no hashes: the catalogue's pinned hash refuses it
    with pytest.raises(SceneError, match="teapot.ply does not match its published SHA-256 .the catalogue"):
        load_scene("teapot")
    # a folder whose SHA256SUMS publishes this file: its triangle count still says it is not the catalogued one
    import hashlib

    digest = hashlib.sha256((tmp_path / "teapot.ply").read_bytes()).hexdigest()
    (tmp_path / "SHA256SUMS").write_text(f"{digest}  teapot.ply\n")
    with pytest.raises(SceneError, match="12 triangles, the catalogue expects 6320"):
        load_scene("teapot")
    # a deliberately different copy, the check switched off: it loads under the catalogue's name
    monkeypatch.setenv(catalogue.SCENE_CHECK_ENV_VAR, "1")
    assert load_scene("teapot").n_triangles == 12


def test_unknown_scene_name_lists_known_names():
    with pytest.raises(SceneError) as err:
        load_scene("no_such_scene")
    msg = str(err.value)
    for name in ["bumpy", "interior", "sponza", "teapot"]:
        assert name in msg
    assert "scene folder" in msg


def test_load_scene_builtin_is_cached():
    assert load_scene("bumpy") is load_scene("bumpy")


def test_load_scene_path(tmp_path):
    p = tmp_path / "ico.obj"
    trimesh.creation.icosphere(subdivisions=1).export(p)
    s = load_scene(str(p))
    assert s.n_triangles == 80 and s.source == str(p.resolve())
    assert load_scene(p) is s


@needs_scene_dir
@pytest.mark.parametrize("name, count", [("teapot", 6320), ("cornell_box", 36)])
def test_catalogue_loads_file_scenes(name, count):
    s = load_scene(name)
    assert s.name == name
    assert s.n_triangles == count == CATALOGUE[name].n_triangles
    assert s.camera == CATALOGUE[name].camera
    assert s.ao_length == pytest.approx(CATALOGUE[name].ao_fraction * s.diagonal)
    assert name in list_scenes()
    assert load_scene(name) is s
    assert load_scene(str(SCENES / CATALOGUE[name].file)).camera == s.camera


@needs_scene_dir
def test_teapot_camera_from_readme():
    cam = load_scene("teapot").camera
    assert cam.eye == (0.0, 4.0, 9.0) and cam.target == (0.0, 1.5, 0.0) and cam.fov_deg == 45.0


# --- the scene folder is found from where the user works; scenes outside the supported band --


def test_scene_folder_is_found_from_the_working_directory_upward(tmp_path, monkeypatch):
    from simt_raycast import catalogue

    monkeypatch.delenv(catalogue.SCENES_ENV_VAR, raising=False)
    shared = tmp_path / "shared" / "scenes"
    shared.mkdir(parents=True)
    checkout = tmp_path / "checkout" / "deeper"
    checkout.mkdir(parents=True)
    monkeypatch.chdir(checkout)  # as after `pip install .` in a checkout beside shared/
    assert catalogue.scene_dir() == shared
    monkeypatch.setenv(catalogue.SCENES_ENV_VAR, str(tmp_path / "nowhere"))
    assert catalogue.scene_dir() is None
    with pytest.raises(SceneError, match="nowhere"):
        catalogue.load_scene("sponza")


def test_scene_outside_the_supported_coordinates_is_refused_with_its_extent():
    from simt_raycast.scenes import SUPPORTED_COORDINATES

    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32)
    assert Scene("ok", tri * np.float32(1e8), "x", CAM, 1.0).n_triangles == 1
    for scale in (1e20, 1e15, 1e-12):
        with pytest.raises(SceneError, match=r"extent \(0, 0, 0\) \.\. \(.*\) \(largest coordinate .*\) is outside "
                                             r"the supported 1e-09 \.\. 1e\+09"):
            Scene("big", tri * np.float32(scale), "x", CAM, 1.0)
    assert SUPPORTED_COORDINATES == (1e-9, 1e9)


def test_damaged_text_mesh_and_a_directory_are_one_line_errors(tmp_path):
    from simt_raycast.catalogue import load_scene

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n\xff\xfe\x00garbage\x80\x81")
    with pytest.raises(SceneError, match="bad.ply: not a PLY mesh, or a damaged one .bytes that are not text"):
        load_mesh(bad)
    with pytest.raises(SceneError, match="is a directory, not a mesh file"):
        load_scene(str(tmp_path))
