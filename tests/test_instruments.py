import numpy as np
import open3d as o3d
import pytest
import yaml

from tipseg.errors import TipsegError
from tipseg.geometry import look_at
from tipseg.instruments import (
    BUILTIN_MODELS,
    JAW_RANGE,
    PSMJoints,
    builtin_model,
    forward_kinematics,
    load_cad_instrument,
    load_instrument,
    write_cad_instrument,
)
from tipseg.instruments.kinematics import WRIST_LINK_A


def test_zero_pose_lies_on_the_shaft_axis():
    rcm = look_at((0.05, -0.02, 0.0), (0.0, 0.0, 0.1))
    shaft = rcm.rotation.apply([0, 0, 1])
    poses = forward_kinematics(PSMJoints(insertion=0.12, roll=0.7, jaw=0.4), rcm)
    # the wrist-pitch axis sits insertion - 0.0156 m beyond the RCM; the yaw axis 9.1 mm further
    np.testing.assert_allclose(poses["base"].position, rcm.position + (0.12 - 0.0156) * shaft, atol=1e-9)
    np.testing.assert_allclose(poses["tip"].position, poses["base"].position + WRIST_LINK_A * shaft, atol=1e-9)
    for part in ("base", "tip"):  # base z and tip z (the jaws) along the shaft when the wrist is straight
        np.testing.assert_allclose(poses[part].rotation.apply([0, 0, 1]), shaft, atol=1e-9)


@pytest.mark.parametrize("angle", [0.4, -0.9, np.pi / 2])
def test_wrist_pitch_and_yaw_bend_by_their_angle(angle):
    base = forward_kinematics(PSMJoints(insertion=0.1))
    bent = forward_kinematics(PSMJoints(insertion=0.1, wrist_pitch=angle))
    link = bent["tip"].position - bent["base"].position
    assert np.isclose(np.linalg.norm(link), WRIST_LINK_A)
    assert np.isclose(np.arccos(link[2] / WRIST_LINK_A), abs(angle))  # shaft along world z here
    yawed = forward_kinematics(PSMJoints(insertion=0.1, wrist_yaw=angle))
    jaws = yawed["tip"].rotation.apply([0, 0, 1])
    assert np.isclose(np.arccos(np.clip(jaws[2], -1, 1)), abs(angle))
    np.testing.assert_allclose(yawed["tip"].position, base["tip"].position, atol=1e-12)  # yaw turns about the tip origin


def test_remote_centre_of_motion_is_kept():
    rng = np.random.default_rng(1)
    rcm = look_at((0.07, -0.03, 0.01), (0.0, 0.0, 0.08))
    for _ in range(10):
        q = PSMJoints(*rng.uniform(-0.6, 0.6, 2), rng.uniform(0.05, 0.2), *rng.uniform(-1.5, 1.5, 3), 0.3)
        base = forward_kinematics(q, rcm)["base"]
        axis = base.rotation.apply([0, 0, 1])
        offset = rcm.position - base.position  # the RCM lies on the shaft axis, behind the base frame
        assert np.linalg.norm(np.cross(offset, axis)) < 1e-9 and offset @ axis < 0


def test_jaw_clipped_to_range():
    assert PSMJoints(jaw=3.0).clipped().jaw == pytest.approx(JAW_RANGE[1])
    assert PSMJoints(jaw=-3.0).clipped().jaw == pytest.approx(JAW_RANGE[0])


@pytest.mark.parametrize("name", BUILTIN_MODELS)
def test_builtin_models_have_realistic_sizes(name):
    m = builtin_model(name)
    shaft = np.asarray(m.part_mesh("base").vertices)
    assert np.ptp(shaft[:, 0]) == pytest.approx(0.008, abs=2e-4)  # 8 mm shaft
    tip = np.asarray(m.part_mesh("tip", jaw=0.0).vertices)
    assert 0.010 <= tip[:, 2].max() <= 0.0135  # jaws 10-13 mm from the hinge
    wrist = np.asarray(m.part_mesh("wrist").vertices)
    assert wrist[:, 0].max() == pytest.approx(WRIST_LINK_A + 0.0026, abs=3e-4)  # yaw hub at 9.1 mm
    opened = np.asarray(m.part_mesh("tip", jaw=1.0).vertices)
    assert np.ptp(opened[:, 1]) > np.ptp(tip[:, 1]) + 0.005  # opening the jaws spreads them
    assert m.hinged_jaws


def test_a_rigid_tip_has_no_hinged_jaws():
    from tipseg.instruments.model import InstrumentModel, MeshPiece

    m = builtin_model(BUILTIN_MODELS[0])
    rigid = InstrumentModel("rigid", [MeshPiece(pc.part, pc.mesh, frame=pc.frame) for pc in m.pieces])
    assert not rigid.hinged_jaws


def test_decimation_is_cached_and_keeps_a_floor():
    m = builtin_model("large_needle_driver")
    full, dec = m.triangle_count(1), m.triangle_count(10)
    assert full / 12 < dec < full / 3  # about 1/10, small pieces keep 64 triangles
    assert m.piece_arrays(10) is m.piece_arrays(10.0)
    assert all(m.convex_pieces(10)[:2])  # the shaft and its collar stay convex


def test_cad_round_trip_and_bad_input(tmp_path):
    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "instruments" / "cad", units="mm")
    loaded = load_instrument("instruments/cad", tmp_path)
    ref = builtin_model("cadiere_forceps")
    assert loaded.triangle_count() == ref.triangle_count()
    np.testing.assert_allclose(np.asarray(loaded.part_mesh("tip", 0.5).get_axis_aligned_bounding_box().get_extent()),
                               np.asarray(ref.part_mesh("tip", 0.5).get_axis_aligned_bounding_box().get_extent()), atol=1e-6)
    (folder / "wrist.ply").unlink()
    with pytest.raises(TipsegError, match="wrist.ply: mesh file not found"):
        load_cad_instrument(folder)
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    spec["units"] = "inch"
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match="units"):
        load_cad_instrument(folder)
    with pytest.raises(TipsegError, match="outside the dataset"):
        load_instrument("../elsewhere", tmp_path)
    with pytest.raises(TipsegError, match="unknown built-in"):
        load_instrument("builtin:laser_sword")


def test_cad_units_as_a_number_and_the_size_check(tmp_path):
    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    ref = load_cad_instrument(folder)
    spec["units"] = 0.001  # metres per mesh unit: the same as mm
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    same = load_cad_instrument(folder)
    np.testing.assert_allclose(np.asarray(same.pieces[0].mesh.vertices), np.asarray(ref.pieces[0].mesh.vertices))
    for units, needle in ((1.0, "spans 413 m"), (1e-6, "spans 0.000413 m"), (-2.0, "positive number")):
        spec["units"] = units  # mm meshes read as metres (metres long) or as microns
        (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
        with pytest.raises(TipsegError, match="units") as err:
            load_cad_instrument(folder)
        assert needle in str(err.value) and "instrument.yaml" in str(err.value)
    spec["units"] = "mm"
    spec["parts"]["base"] = "base.3ds"
    (folder / "base.3ds").write_text("x")
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match=r"unsupported mesh format '.3ds'; supported: .stl, .obj, .ply.*\.dae"):
        load_cad_instrument(folder)


def test_collada_meshes_are_read_with_their_unit_checked(tmp_path):
    """The dVRK ships COLLADA (.dae): read with trimesh + pycollada; its <unit> must agree with instrument.yaml."""
    import trimesh

    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    ref = load_cad_instrument(folder)
    base = trimesh.load(folder / spec["parts"]["base"], force="mesh")
    text = trimesh.exchange.dae.export_collada(base).decode()  # trimesh writes no <unit>: add the file's own
    assert "<unit" not in text and text.count("</asset>") == 1
    (folder / "base.dae").write_text(text.replace("</asset>", '<unit meter="0.001" name="millimeter"/></asset>'))
    spec["parts"]["base"] = "base.dae"
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    got = load_cad_instrument(folder)
    ext = lambda m: np.ptp(np.asarray(m.pieces[0].mesh.vertices), axis=0)
    np.testing.assert_allclose(ext(got), ext(ref), rtol=1e-6)
    spec["units"] = "m"  # the file says millimetres
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TipsegError, match=r"says 1 unit = 0.001 m but instrument.yaml's units give 1 m"):
        load_cad_instrument(folder)
    spec["units"] = "mm"
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    (folder / "base.dae").write_text("<COLLADA/>")
    with pytest.raises(TipsegError, match="COLLADA file not readable"):
        load_cad_instrument(folder)


def test_a_piece_labelled_wrist_but_posed_by_the_base_frame(tmp_path):
    """The dVRK roll link carries the proximal clevis (posed by base) that EndoVis labels wrist."""
    from tipseg.instruments.model import MeshPiece

    folder = write_cad_instrument(builtin_model("cadiere_forceps"), tmp_path / "cad", units="mm")
    clevis = o3d.geometry.TriangleMesh.create_box(0.004, 0.004, 0.004).translate((-0.002, -0.002, -0.006))
    o3d.io.write_triangle_mesh(str(folder / "clevis.ply"), clevis.scale(1000.0, center=np.zeros(3)))
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    spec["parts"]["wrist"] = [spec["parts"]["wrist"], {"file": "clevis.ply", "frame": "base"}]
    (folder / "instrument.yaml").write_text(yaml.safe_dump(spec))
    model = load_cad_instrument(folder)
    piece = next(pc for pc in model.pieces if pc.frame == "base")
    assert piece.part == "wrist"
    poses = forward_kinematics(PSMJoints(wrist_pitch=0.8))
    T = next(T for pc, _, _, T in model.piece_transforms(poses, 0.3) if pc is piece)
    np.testing.assert_allclose(T, poses["base"].matrix)  # moves with the base, not with the wrist's pitch
    again = load_cad_instrument(write_cad_instrument(model, tmp_path / "again"))
    assert [(pc.part, pc.frame) for pc in again.pieces].count(("wrist", "base")) == 1
    with pytest.raises(ValueError, match="unknown frame"):
        MeshPiece("wrist", clevis, frame="elbow")


def test_unfaithful_decimation_of_user_cad_is_lowered_and_said(tmp_path):
    """A triangle soup (every triangle's corners apart, as STL stores them) falls apart under quadric
    decimation; the check lowers the rate for that piece and says so. Read through load_cad_instrument the
    same mesh is merged first and keeps its rate."""
    from tipseg.instruments.model import DECIMATION_TOLERANCE, InstrumentModel, MeshPiece, decimation_fidelity

    torus = o3d.geometry.TriangleMesh.create_torus(0.01, 0.003, 40, 20)
    v, f = np.asarray(torus.vertices), np.asarray(torus.triangles)
    soup = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v[f].reshape(-1, 3)),
                                     o3d.utility.Vector3iVector(np.arange(3 * len(f)).reshape(-1, 3)))
    assert decimation_fidelity(soup, 10) < 0.5 < decimation_fidelity(torus, 10)
    box = o3d.geometry.TriangleMesh.create_box(0.004, 0.004, 0.004)
    model = InstrumentModel("soup", [MeshPiece("base", soup), MeshPiece("wrist", box), MeshPiece("tip", box)],
                            check_decimation=True)
    with pytest.warns(UserWarning, match="decimation 10 is not faithful"):
        arrays = model.piece_arrays(10.0)
    assert len(model.decimation_notes) == 1 and "piece 0 (base)" in model.decimation_notes[0]
    used = float(model.decimation_notes[0].rsplit("using ", 1)[1])
    assert used < 10 and (used == 1.0 or decimation_fidelity(soup, used) >= DECIMATION_TOLERANCE)
    assert len(arrays[0][2]) > len(f) / 10  # more triangles kept than rate 10 would keep
    o3d.io.write_triangle_mesh(str(tmp_path / "soup.stl"), soup.compute_triangle_normals())
    from tipseg.instruments.cad import read_mesh

    merged = read_mesh(tmp_path / "soup.stl", 1.0)
    assert len(merged.vertices) < len(soup.vertices) and decimation_fidelity(merged, 10) > 0.5
