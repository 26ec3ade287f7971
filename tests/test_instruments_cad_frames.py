"""User CAD whose meshes sit in their own link frames: per-piece origins, the joint-gap check, the drawing,
and the catalogue of broken CAD meshes (issue 17)."""

from __future__ import annotations

import shutil

import numpy as np
import open3d as o3d
import pytest
import yaml
from PIL import Image
from scipy.spatial.transform import Rotation

from tipseg.data import validate_dataset
from tipseg.data.example import write_example_dataset
from tipseg.errors import TipsegError
from tipseg.instruments import builtin_model, load_cad_instrument, write_cad_instrument

#: where each mesh's own (link) frame lies in its part frame: metres and URDF roll-pitch-yaw
ORIGINS = {"base.ply": ([0.0, 0.0, -0.2], [0.0, 0.0, 0.5]),  # a URDF shaft link framed 200 mm back, turned
           "wrist.ply": ([0.0045, 0.0, 0.0], [np.pi / 2, 0.0, 0.0]),
           "tip_upper.ply": ([0.0, 0.003, 0.012], [0.3, -0.2, 0.1]),
           "tip_lower.ply": ([0.0, -0.003, 0.012], [-0.3, 0.2, -0.1]),
           "tip.ply": ([0.001, 0.0, 0.006], [0.0, 0.0, 1.0])}


def _matrix(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def _in_link_frames(folder):
    """Rewrite each mesh of a CAD folder (mm) in its link frame: x_link = inv(origin) x_part."""
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    for name, (xyz, rpy) in ORIGINS.items():
        if not (folder / name).is_file():
            continue
        mesh = o3d.io.read_triangle_mesh(str(folder / name))
        T = _matrix(np.asarray(xyz) * 1000.0, rpy)  # the file is in mm
        mesh.transform(np.linalg.inv(T))
        o3d.io.write_triangle_mesh(str(folder / name), mesh)
    return spec


def _with_origins(spec: dict) -> dict:
    def entry(name):
        xyz, rpy = ORIGINS[name]
        return {"file": name, "origin": {"xyz": [float(v) for v in xyz], "rpy": [float(v) for v in rpy]}}

    parts = spec["parts"]
    out = dict(spec, parts={"base": entry(parts["base"]), "wrist": entry(parts["wrist"]),
                            "tip": {k: entry(v) for k, v in parts["tip"].items()}})
    return out


@pytest.fixture()
def link_frame_cad(tmp_path):
    folder = write_cad_instrument(builtin_model("large_needle_driver"), tmp_path / "instruments" / "lnd", units="mm")
    spec = _in_link_frames(folder)
    return folder, spec


def test_meshes_in_link_frames_are_flagged_and_pass_with_their_origins(link_frame_cad):
    folder, spec = link_frame_cad
    with pytest.raises(TipsegError, match="do not meet at the joints") as err:
        load_cad_instrument(folder)  # it loaded, and rendered a shaft through the jaws
    msg = str(err.value)
    assert "instrument.yaml" in msg and "\n" not in msg
    assert "base's far end (largest z) is 19" in msg and "tip's near end" in msg and "origin" in msg, msg
    (folder / "instrument.yaml").write_text(yaml.safe_dump(_with_origins(spec)))
    model = load_cad_instrument(folder)
    ref = builtin_model("large_needle_driver")
    for part in ("base", "wrist", "tip"):  # the origins put every piece back where the built-in has it
        a, b = np.asarray(model.part_mesh(part, 0.4).vertices), np.asarray(ref.part_mesh(part, 0.4).vertices)
        np.testing.assert_allclose([a.min(axis=0), a.max(axis=0)], [b.min(axis=0), b.max(axis=0)], atol=2e-6)
    assert model.triangle_count() == ref.triangle_count()
    from tipseg.instruments.joints import joint_gaps

    assert max(g.gap_m for g in joint_gaps(model)) < 0.0045


def test_validate_reports_the_gap(link_frame_cad, tmp_path):
    folder, _ = link_frame_cad
    root = write_example_dataset(tmp_path / "ex", procedures=("cadaver_tme",), n_frames=1)
    shutil.copytree(folder, root / "instruments" / "lnd")
    text = (root / "dataset.yaml").read_text()
    (root / "dataset.yaml").write_text(text.replace("instruments:\n", "instruments:\n  lnd: instruments/lnd\n", 1))
    problems = [str(p) for p in validate_dataset(root).problems]
    assert any("instruments.lnd" in p and "do not meet at the joints" in p and "mm from the" in p for p in problems), problems


def test_a_wrong_unit_ten_times_too_small_is_caught_by_the_joints(tmp_path):
    """Millimetre meshes declared as 0.1 mm units still span 41 mm (the size check passes); the wrist link
    is then 0.9 mm long and misses the hinge."""
    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    spec["units"] = 0.0001
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match=r"wrist's far end \(largest x\) is 7\.\d mm from the jaw hinge"):
        load_cad_instrument(folder)


def test_the_origin_field_is_checked(tmp_path):
    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    spec["parts"]["base"] = {"file": spec["parts"]["base"], "origin": {"xyz": [0.0, 0.0], "rpy": [0, 0, 0]}}
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match="instrument.yaml.*xyz") as err:
        load_cad_instrument(folder)
    assert "\n" not in str(err.value)
    spec["parts"]["base"]["origin"] = {"xyz": [0.0, 0.0, float("nan")]}
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match="instrument.yaml: origin .*not finite"):
        load_cad_instrument(folder)


def test_show_instrument_draws_parts_frames_and_gaps(link_frame_cad, tmp_path, tipseg_main):
    folder, spec = link_frame_cad
    root = write_example_dataset(tmp_path / "ex", procedures=("cadaver_tme",), n_frames=1)
    shutil.copytree(folder, root / "instruments" / "lnd")
    text = (root / "dataset.yaml").read_text()
    (root / "dataset.yaml").write_text(text.replace("instruments:\n", "instruments:\n  lnd: instruments/lnd\n", 1))
    code, out, err = tipseg_main("show", root, "--instrument", "lnd", "--out", tmp_path / "parts.png")
    assert code == 0, err
    assert "wrong: base's far end" in out  # drawn although it does not load for rendering
    img = np.asarray(Image.open(tmp_path / "parts.png").convert("RGB")).astype(int)
    assert img.shape[0] > 300 and img.shape[1] > 800
    blue = (img[..., 2] > 150) & (img[..., 0] < 120)
    red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert blue.sum() > 500 and red.sum() > 100  # the base and the tip are drawn
    code, _, err = tipseg_main("show", root, "--instrument", "lnd", "--out", tmp_path / "parts.png")
    assert code == 2 and "exists (use --overwrite" in err
    (root / "instruments" / "lnd" / "instrument.yaml").write_text(yaml.safe_dump(_with_origins(spec)))
    code, out, err = tipseg_main("show", root, "--instrument", "lnd", "--out", tmp_path / "parts.png", "--overwrite")
    assert code == 0 and "wrong" not in out and "base's far end" in out, out + err
    code, out, err = tipseg_main("show", root, "--instrument", "builtin:curved_scissors", "--out", tmp_path / "b.png")
    assert code == 0 and (tmp_path / "b.png").is_file(), err
    code, _, err = tipseg_main("show", root, "--instrument", "laser", "--out", tmp_path / "c.png")
    assert code == 2 and "not in dataset.yaml" in err


# --- catalogue: CAD meshes broken the ways they come ------------------------------------------------------

def _no_faces(folder, name):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).normal(size=(50, 3))))
    o3d.io.write_point_cloud(str(folder / name), pc)


def _nan_vertex(folder, name):
    mesh = o3d.io.read_triangle_mesh(str(folder / name))
    v = np.asarray(mesh.vertices)
    v[0] = np.nan
    mesh.vertices = o3d.utility.Vector3dVector(v)
    o3d.io.write_triangle_mesh(str(folder / name), mesh, write_ascii=True)


CAD_CASES = {
    "no faces (a point cloud)": (_no_faces, "wrist.ply: mesh has no triangles"),
    "empty file": (lambda f, n: (f / n).write_bytes(b""), "wrist.ply: mesh has no triangles"),
    "garbage bytes": (lambda f, n: (f / n).write_bytes(b"\x00\xff" * 100), "wrist.ply: mesh has no triangles"),
    "NaN vertex": (_nan_vertex, "wrist.ply: 1 vertices are NaN or infinite"),
    "missing part file": (lambda f, n: (f / n).unlink(), "wrist.ply: mesh file not found"),
}


@pytest.mark.parametrize("case", CAD_CASES)
def test_a_broken_cad_mesh_is_one_error_naming_the_file(tmp_path, case):
    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    make, needle = CAD_CASES[case]
    make(folder, "wrist.ply")
    with pytest.raises(TipsegError, match=needle) as err:
        load_cad_instrument(folder)
    assert "\n" not in str(err.value)


def test_jaws_turned_in_their_own_frame_are_flagged_by_the_axis_check(tmp_path):
    """AMBF's raw gripper meshes have their origin at the hinge (every end gap passes) but the jaws along y."""
    folder = write_cad_instrument(builtin_model("large_needle_driver"), tmp_path / "cad", units="mm")
    for name in ("tip_upper.ply", "tip_lower.ply"):
        mesh = o3d.io.read_triangle_mesh(str(folder / name))
        o3d.io.write_triangle_mesh(str(folder / name), mesh.transform(_matrix([0, 0, 0], [np.pi / 2, 0, 0])))
    with pytest.raises(TipsegError, match=r"tip reaches 10\.\d mm sideways but \d\.\d mm along its axis \(along tip z\)"):
        load_cad_instrument(folder)


@pytest.mark.parametrize("text", ["name: !!python/object/apply:os.system ['touch PWNED']\n", "\x00\xff binary",
                                  "name: x\nunits: mm\nparts: {base: b.stl}\n"])
def test_a_bad_instrument_yaml_is_one_line_and_runs_nothing(tmp_path, monkeypatch, text):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "cad"
    folder.mkdir()
    (folder / "instrument.yaml").write_bytes(text.encode("latin-1"))
    with pytest.raises(TipsegError, match="instrument.yaml") as err:
        load_cad_instrument(folder)
    assert "\n" not in str(err.value) and not (tmp_path / "PWNED").exists()
