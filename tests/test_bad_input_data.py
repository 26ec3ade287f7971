"""The bad-input catalogue of the dataset readers (docs/reliability.md, docs/data-format.md).

Each case damages a copy of the small example dataset the way files break in the wild and asserts what
``tipseg validate`` does: a one-line problem naming the file (and field), exit 2, no traceback; or, for
a documented repair / an accepted variant, exit 0. For every case the frame loader used by render and
train (``Procedure.load_frame``, ``load_mask``) must agree: it raises a one-line ``TipsegError`` exactly
when ``validate`` rejects the dataset (one shared check), except for the whole-log plausibility checks
(``kinematics_checks``), which only ``validate`` runs.
"""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from tipseg.data import labelme_to_label_map, read_dataset
from tipseg.data.example import write_example_dataset
from tipseg.errors import DataFormatError, TipsegError

P = "porcine_distal_gastrectomy"
W, H = 160, 120


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_example_dataset(tmp_path_factory.mktemp("bad-input") / "ex", procedures=(P, "cadaver_tme"), n_frames=2)


@pytest.fixture()
def example(pristine, tmp_path) -> Path:
    root = tmp_path / "ex"
    shutil.copytree(pristine, root)
    return root


# ---------------------------------------------------------------------------------------------------
# ways to break a file
# ---------------------------------------------------------------------------------------------------
def _proc(root: Path) -> Path:
    return root / P


def _rgb(h=H, w=W, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _image(root: Path, img: np.ndarray, name="left/000000.png") -> None:
    assert cv2.imwrite(str(_proc(root) / name), img)


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _jpeg(root: Path, truncate: bool) -> None:
    proc = _proc(root)
    assert cv2.imwrite(str(proc / "left" / "000000.jpg"), _rgb())
    if truncate:
        _truncate(proc / "left" / "000000.jpg")
    _replace(proc / "frames.csv", "left/000000.png", "left/000000.jpg")


def _replace(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


def _label(root: Path, edit, fid="000000") -> None:
    path = _proc(root) / "labels" / f"{fid}.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _shapes(edit):
    def go(doc):
        for s in doc["shapes"]:
            edit(s)
    return go


def _move_points(dx: float, dy: float = 0.0):
    return _shapes(lambda s: s.__setitem__("points", [[x + dx, y + dy] for x, y in s["points"]]))


def _kin(root: Path, edit) -> None:
    """``edit(list of [field, ...] rows without the header)`` on procedure P's kinematics.csv."""
    path = _proc(root) / "kinematics.csv"
    lines = path.read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    edit(rows)
    path.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")


def _set(col: int, value: str, line: int = 3):
    def go(rows):
        rows[line - 2][col] = value
    return go


def _bytes(rel: str, transform):
    def go(root):
        path = _proc(root) / rel if not rel.startswith("/") else root / rel[1:]
        path.write_bytes(transform(path.read_bytes()))
    return go


BOM = b"\xef\xbb\xbf"
ONE_PX_PNG = cv2.imencode(".png", np.zeros((1, 1, 3), np.uint8))[1].tobytes()
TINY = np.zeros((H, W, 3), np.uint8)


def _rgba(alpha: int):
    img = np.dstack([_rgb(), np.full((H, W), alpha, np.uint8)])
    img[0, 0, 3] = alpha
    return img


def _shift_clock(rows):  # a clock jump: the log's second half 100 s later
    for r in rows:
        if float(r[0]) >= 0.4:
            r[0] = repr(float(r[0]) + 100.0)


def _duplicate_row_set(rows):
    rows[7:7] = [list(r) for r in rows[:7]]  # the t=0 row set twice


def _swap_row_sets(rows):
    rows[:14] = rows[7:14] + rows[:7]


def _jaw_everywhere(value: str):
    def go(rows):
        for r in rows:
            if r[3] == "tip":
                r[11] = value
    return go


def _bow_tie(doc):
    doc["shapes"] = [{"label": "base", "points": [[10, 10], [50, 50], [50, 10], [10, 50]], "group_id": 0,
                      "shape_type": "polygon", "flags": {}}]


def _partly_outside(doc):
    doc["shapes"] = [{"label": "base", "points": [[-30, -30], [40, -30], [40, 40], [-30, 40]], "group_id": 0,
                      "shape_type": "polygon", "flags": {}}]


def _symlink_out(root: Path) -> None:  # a link inside the dataset to a file outside it counts as outside
    outside = root.parent / "outside.png"
    shutil.copy(_proc(root) / "left/000000.png", outside)
    (_proc(root) / "left/000000.png").unlink()
    (_proc(root) / "left/000000.png").symlink_to(outside)


def _image_data(raw: bytes):
    return lambda doc: doc.__setitem__("imageData", base64.b64encode(raw).decode())


# (id, damage, outcome): outcome is a needle of the expected one-line problem (validate exits 2 and the loader
# raises), or None (accepted: validate exits 0 and every frame loads). `validate_only` cases are plausibility
# checks of the whole log that the loader does not run.
CASES = [
    # images (left/right frames)
    ("image-truncated-png", lambda r: _truncate(_proc(r) / "left/000000.png"), "cannot read left image: truncated PNG"),
    ("image-cut-before-iend", lambda r: _bytes("left/000000.png", lambda b: b[:-12])(r), "truncated PNG"),
    ("image-truncated-jpeg", lambda r: _jpeg(r, truncate=True), "truncated JPEG"),
    ("image-jpeg", lambda r: _jpeg(r, truncate=False), None),
    ("image-empty", lambda r: (_proc(r) / "left/000000.png").write_bytes(b""), "left image file is empty"),
    ("image-not-an-image", lambda r: (_proc(r) / "left/000000.png").write_text("hello"), "not an image file"),
    ("image-missing", lambda r: (_proc(r) / "left/000000.png").unlink(), "left image"),
    ("image-wrong-size", lambda r: _image(r, _rgb(60, 80)), "left image is 80x60, camera.yaml says 160x120"),
    ("image-16-bit", lambda r: _image(r, _rgb().astype(np.uint16) * 257), "uint16 pixels (16-bit)"),
    ("image-grayscale", lambda r: _image(r, _rgb()[..., 0]), "left image is grayscale (1 channel)"),
    ("image-transparent", lambda r: _image(r, _rgba(128)), "transparent pixels"),
    ("image-opaque-alpha", lambda r: _image(r, _rgba(255)), None),
    ("image-right-truncated", lambda r: _truncate(_proc(r) / "right/000001.png"), "cannot read right image"),
    ("mask-truncated", lambda r: _truncate(_proc(r) / "masks/000001.png"), "cannot read mask image: truncated PNG"),
    # LabelMe JSON
    ("labelme-truncated", lambda r: _truncate(_proc(r) / "labels/000000.json"), "not valid JSON"),
    ("labelme-empty", lambda r: (_proc(r) / "labels/000000.json").write_bytes(b""), "empty file"),
    ("labelme-latin1", _bytes("labels/000000.json", lambda b: b.replace(b'"flags": {}', b'"flags": {"\xe9": 1}')),
     "not UTF-8 text"),
    ("labelme-utf8-bom", _bytes("labels/000000.json", lambda b: BOM + b), None),
    ("labelme-label-list", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("label", ["tip"])),
     "shapes[0] (label ['tip']): unknown label"),
    ("labelme-label-case", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("label", "WRIST")),
     "unknown label; expected one of base, wrist, tip; did you mean 'wrist'?"),
    ("labelme-label-space", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("label", "Tip ")),
     "did you mean 'tip'?"),
    ("labelme-label-unknown", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("label", "clasper")),
     "shapes[0] (label 'clasper'): unknown label"),
    ("labelme-all-outside", lambda r: _label(r, _move_points(W + 50)), "covers no pixel of the 160x120 image"),
    ("labelme-far-outside", lambda r: _label(r, _move_points(3e8, 3e8)), "far outside the 160x120 image"),
    ("labelme-nan-point", lambda r: _label(r, lambda d: d["shapes"][0]["points"][0].__setitem__(0, float("nan"))),
     "points are not all finite numbers"),
    ("labelme-partly-outside", lambda r: _label(r, _partly_outside), None),
    ("labelme-self-intersecting", lambda r: _label(r, _bow_tie), None),
    ("labelme-two-points", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("points", [[1, 1], [5, 5]])),
     "a polygon needs at least 3 points, got 2"),
    ("labelme-shapes-not-list", lambda r: _label(r, lambda d: d.__setitem__("shapes", {"a": 1})),
     "'shapes' must be a list"),
    ("labelme-wrong-image-size", lambda r: _label(r, lambda d: d.__setitem__("imageWidth", 320)),
     "imageWidth is 320, the image is 160x120"),
    ("labelme-group-id-too-big", lambda r: _label(r, lambda d: d["shapes"][0].__setitem__("group_id", 5)),
     "group_id 5 but the procedure's kinematics have 2 arm(s)"),
    ("labelme-imagepath-dotdot", lambda r: _label(r, lambda d: d.__setitem__("imagePath", "../../../../x.png")),
     "imagePath '../../../../x.png' escapes the dataset folder"),
    ("labelme-imagepath-absolute", lambda r: _label(r, lambda d: d.__setitem__("imagePath", "/etc/passwd")),
     "imagePath '/etc/passwd' escapes the dataset folder"),
    ("labelme-imagepath-not-string", lambda r: _label(r, lambda d: d.__setitem__("imagePath", 3)),
     "imagePath must be a non-empty string"),
    ("labelme-imagedata-not-base64", lambda r: _label(r, lambda d: d.__setitem__("imageData", "%%%")),
     "imageData is not valid base64"),
    ("labelme-imagedata-garbage", lambda r: _label(r, _image_data(b"not a png")), "imageData (9 bytes) does not decode"),
    ("labelme-imagedata-other-size", lambda r: _label(r, _image_data(ONE_PX_PNG)), "imageData holds a 1x1 image"),
    ("labelme-imagedata-good", lambda r: _label(r, _image_data(cv2.imencode(".png", TINY)[1].tobytes())), None),
    # kinematics.csv
    ("kinematics-utf8-bom", _bytes("kinematics.csv", lambda b: BOM + b), None),
    ("kinematics-latin1", _bytes("kinematics.csv", lambda b: b.replace(b"psm1", b"psm\xe9", 1)), "not UTF-8 text"),
    ("kinematics-utf16", _bytes("kinematics.csv", lambda b: b.decode().encode("utf-16")),
     "not UTF-8 text (invalid start byte at byte 0); UTF-16? save it as UTF-8"),
    ("kinematics-empty", lambda r: (_proc(r) / "kinematics.csv").write_bytes(b""), "empty file; expected the header"),
    ("kinematics-truncated", lambda r: _truncate(_proc(r) / "kinematics.csv", 0.7), "kinematics.csv:"),
    ("kinematics-binary", _bytes("kinematics.csv", lambda b: b[:200] + b"\x00\x01\x02" + b[200:]), "kinematics.csv:"),
    ("kinematics-nan", lambda r: _kin(r, _set(4, "nan")), "kinematics.csv:3: x is 'nan', not a finite number"),
    ("kinematics-inf", lambda r: _kin(r, _set(6, "-inf")), "kinematics.csv:3: z is '-inf', not a finite number"),
    ("kinematics-zero-quaternion", lambda r: _kin(r, lambda rows: rows[1].__setitem__(slice(7, 11), ["0"] * 4)),
     "kinematics.csv:3: quaternion (qx,qy,qz,qw)=(0.0, 0.0, 0.0, 0.0) has norm 0.000000, not 1"),
    ("kinematics-non-unit-quaternion", lambda r: _kin(r, lambda rows: rows[0].__setitem__(slice(7, 11),
                                                                                         ["0", "0", "0", "1.5"])),
     "kinematics.csv:2: quaternion (qx,qy,qz,qw)=(0.0, 0.0, 0.0, 1.5) has norm 1.500000"),
    ("kinematics-nearly-unit-quaternion", lambda r: _kin(r, lambda rows: rows[0].__setitem__(10, "1.0005")), None),
    ("kinematics-duplicated-timestamps", lambda r: _kin(r, _duplicate_row_set), "has a second camera row at t=0 s"),
    ("kinematics-unsorted", lambda r: _kin(r, _swap_row_sets), "timestamps are not sorted: 0 s comes after 0.2 s"),
    ("kinematics-clock-jump", lambda r: _kin(r, _shift_clock),
     "frames.csv:3 (frame 000001): no camera kinematics within 0.15 s of t=0.53 s"),
    ("kinematics-unknown-column", _bytes("kinematics.csv", lambda b: b.replace(b",jaw\n", b",gripper\n", 1)),
     "unknown column(s) gripper"),
    ("kinematics-open-quote", _bytes("kinematics.csv", lambda b: b'"' + b), "kinematics.csv:1: missing column(s) timestamp_s"),
    ("kinematics-jaw-degrees", lambda r: _kin(r, _jaw_everywhere("30")), "have a jaw above pi: degrees?"),
    # camera.yaml
    ("camera-empty", lambda r: (_proc(r) / "camera.yaml").write_bytes(b""), "camera.yaml: empty file"),
    ("camera-truncated", lambda r: _truncate(_proc(r) / "camera.yaml", 0.3), "camera.yaml: "),
    ("camera-latin1", _bytes("camera.yaml", lambda b: b + b"# \xe9\n"), "camera.yaml: not UTF-8 text"),
    ("camera-utf8-bom", _bytes("camera.yaml", lambda b: BOM + b), None),
    ("camera-nan-fx", _bytes("camera.yaml", lambda b: b.replace(b"fx: 114.25184053936917", b"fx: .nan", 1)),
     "left.fx is nan, not a finite number"),
    ("camera-width-string", _bytes("camera.yaml", lambda b: b.replace(b"width: 160", b"width: '160'", 1)),
     "left.width is '160', not a positive integer"),
    ("camera-size-of-another-image", _bytes("camera.yaml", lambda b: b.replace(b"width: 160", b"width: 320", 1)),
     "left image is 160x120, camera.yaml says 320x120"),
    ("camera-python-tag", _bytes("camera.yaml", lambda b: b"x: !!python/object/apply:os.system ['touch PWNED']\n" + b),
     "camera.yaml: not valid YAML"),
    ("camera-not-rigid", _bytes("camera.yaml", lambda b: b.replace(b"- [1.0, 0.0, 0.0, 0.005]", b"- [2.0, 0.0, 0.0, 0.005]")),
     "T_left_right is not a rigid transform"),
    # dataset.yaml
    ("dataset-empty", _bytes("/dataset.yaml", lambda b: b""), "dataset.yaml: empty file"),
    ("dataset-truncated", _bytes("/dataset.yaml", lambda b: b[:30]), "dataset.yaml: "),
    ("dataset-binary", _bytes("/dataset.yaml", lambda b: ONE_PX_PNG), "dataset.yaml: not UTF-8 text"),
    ("dataset-utf8-bom", _bytes("/dataset.yaml", lambda b: BOM + b), None),
    ("dataset-parts", _bytes("/dataset.yaml", lambda b: b.replace(b"[base, wrist, tip]", b"[shaft, wrist, tip]")),
     "parts must be [base, wrist, tip]"),
    ("dataset-instruments-escape", _bytes("/dataset.yaml", lambda b: b.replace(
        b"builtin:large_needle_driver", b"instruments/../../../etc")), "escapes the dataset's instruments/ folder"),
    ("dataset-missing-procedure", _bytes("/dataset.yaml", lambda b: b.replace(b"- cadaver_tme", b"- cadaver_x")),
     "procedures: folder 'cadaver_x' does not exist"),
    ("dataset-parts-not-a-list", _bytes("/dataset.yaml", lambda b: b.replace(b"[base, wrist, tip]", b"true")),
     "parts must be [base, wrist, tip], got True"),
    # frames.csv
    ("frames-utf8-bom", _bytes("frames.csv", lambda b: BOM + b), None),
    ("frames-path-dotdot", _bytes("frames.csv", lambda b: b.replace(b"left/000000.png", b"../../../x.png", 1)),
     "left path '../../../x.png' escapes the dataset folder"),
    ("frames-path-absolute", _bytes("frames.csv", lambda b: b.replace(b"labels/000000.json", b"/etc/passwd", 1)),
     "label path '/etc/passwd' escapes the dataset folder"),
    ("frames-symlink-outside", _symlink_out, "left path 'left/000000.png' escapes the dataset folder"),
    ("frames-duplicate", _bytes("frames.csv", lambda b: b.replace(b"000001,0.53", b"000000,0.53", 1)),
     "frame '000000' is listed twice"),
    ("frames-nan-timestamp", _bytes("frames.csv", lambda b: b.replace(b"0.53", b"nan", 1)), "timestamp_s is 'nan'"),
    ("frames-nul-in-path", _bytes("frames.csv", lambda b: b.replace(b"left/000000.png", b"left/0\x00.png", 1)),
     "left path 'left/0\\x00.png' escapes the dataset folder"),
    ("frames-latin1", _bytes("frames.csv", lambda b: b + b"\xe9"), "frames.csv: not UTF-8 text"),
]
VALIDATE_ONLY = {"kinematics-jaw-degrees"}  # whole-log plausibility (kinematics_checks): validate only


def _load_everything(root: Path) -> None:
    ds = read_dataset(root)
    for proc in ds.procedures.values():
        for i in range(len(proc.frames)):
            proc.load_frame(i)
            proc.load_mask(i)


@pytest.mark.parametrize("damage,needle", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_catalogue(example, tipseg_main, damage, needle, request):
    damage(example)
    code, out, err = tipseg_main("validate", example, "--no-instruments")
    assert "Traceback" not in out + err
    if needle is None:
        assert code == 0, out + err
        _load_everything(example)  # and the loader accepts it too
        return
    assert code == 2, out + err
    lines = out.splitlines()
    hits = [ln for ln in lines if needle in ln]
    assert hits, f"missing {needle!r} in\n{out}"
    assert all(ln.startswith(str(example)) for ln in lines), out  # every problem names its file
    if request.node.callspec.id in VALIDATE_ONLY:
        return
    with pytest.raises(TipsegError) as e:  # the loader refuses it as well (one shared check)
        _load_everything(example)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(example)), str(e.value)


def test_no_python_tag_ran(example, tipseg_main, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    dict(CASES_BY_ID)["camera-python-tag"](example)
    assert tipseg_main("validate", example, "--no-instruments")[0] == 2
    assert not (tmp_path / "PWNED").exists()


CASES_BY_ID = [(c[0], c[1]) for c in CASES]


# ---------------------------------------------------------------------------------------------------
# the fixes of issue 17, each through the outcome the issue saw
# ---------------------------------------------------------------------------------------------------
def test_all_polygons_outside_the_image_is_not_a_valid_empty_label(example, tipseg_main):
    _label(example, _move_points(W + 50))
    code, out, _ = tipseg_main("validate", example, "--no-instruments")
    assert code == 2
    shapes = json.loads((_proc(example) / "labels/000000.json").read_text())["shapes"]
    outers = sum(not s["flags"].get("hole") for s in shapes)
    named = {ln.split(": ")[1] for ln in out.splitlines() if "labels/000000.json: shapes[" in ln}
    assert outers >= 2 and len(named) == outers, out  # one line per polygon, naming it
    assert f"{_proc(example) / 'labels/000000.json'}: shapes[0] (label 'base')" in out


def test_points_near_3e8_px_are_refused_not_overflowed():
    doc = {"shapes": [{"label": "tip", "points": [[-3e8, -3e8], [3e8, -3e8], [3e8, 3e8], [-3e8, 3e8]]}]}
    with pytest.raises(DataFormatError, match=r"shapes\[0\] \(label 'tip'\): point 0 \(-3e\+08, -3e\+08\) is far outside"):
        labelme_to_label_map(doc, 30, 40)


def test_partly_outside_polygons_are_clipped():
    labels, inst = labelme_to_label_map({"shapes": [{"label": "base", "points": [[-10, -10], [20, -10], [20, 20], [-10, 20]],
                                                     "group_id": 1}]}, 30, 40)
    want = np.zeros((30, 40), np.uint8)
    want[:21, :21] = 1  # pixel centres 0..20 (boundary included), the rest of the square is outside
    assert (labels == want).all() and (inst[labels > 0] == 1).all()


def test_self_intersecting_polygon_fills_both_lobes():
    labels, _ = labelme_to_label_map({"shapes": [{"label": "tip", "points": [[0, 0], [20, 20], [20, 0], [0, 20]]}]}, 30, 40)
    assert labels[10, 2] == 3 and labels[10, 18] == 3 and labels[2, 10] == 0  # a bow tie: left and right lobes


def test_kinematics_with_a_utf8_bom_validates_without_derived_lines(example, tipseg_main):
    _bytes("kinematics.csv", lambda b: BOM + b)(example)
    code, out, err = tipseg_main("validate", example, "--no-instruments")
    assert code == 0, out + err
    assert "but the procedure's kinematics have" not in out


def test_group_id_lines_are_not_derived_from_broken_kinematics(example, tipseg_main):
    _kin(example, _set(0, "x"))  # one broken row; the arms are still known, so no group_id line may follow
    _bytes("kinematics.csv", lambda b: b.replace(b"timestamp_s,", b"time,", 1))(example)
    code, out, _ = tipseg_main("validate", example, "--no-instruments")
    assert code == 2 and "missing column(s) timestamp_s" in out
    assert "but the procedure's kinematics have" not in out, out  # (the group_id check)


def test_jaw_out_of_range_reports_count_range_and_hint(example, tipseg_main):
    _kin(example, _jaw_everywhere("2.0"))  # 115 degrees, above the needle driver's 80 on every row set
    code, out, _ = tipseg_main("validate", example, "--no-instruments")
    assert code == 2
    line = next(ln for ln in out.splitlines() if "arm psm1" in ln and "jaw" in ln)
    assert line.startswith(f"{_proc(example) / 'kinematics.csv'}:3: arm psm1: 5 of 5 row sets (values 114.6 to 114.6 "
                           "degrees, t=0 to 0.8 s, first at t=0, 0.2, 0.4, ... s) have a jaw outside"), line
    assert "a gripper or grasper angle" in line and "is not the jaw opening" in line


def test_validate_reports_all_problems_across_files_at_once(example, tipseg_main):
    """Problems in six different files of two procedures, all in one run."""
    picks = {c[0]: c for c in CASES}
    chosen = ["image-truncated-png", "labelme-label-list", "kinematics-nan", "mask-truncated", "image-right-truncated"]
    for name in chosen:
        picks[name][1](example)
    (example / "cadaver_tme" / "labels" / "000001.json").write_text("{")
    _replace(example / "cadaver_tme" / "camera.yaml", "fx: 114.25184053936917", "fx: -1.0")
    code, out, _ = tipseg_main("validate", example, "--no-instruments")
    assert code == 2
    for name in chosen:
        assert picks[name][2] in out, (name, out)
    assert f"{example / 'cadaver_tme' / 'labels' / '000001.json'}: not valid JSON" in out
    assert f"{example / 'cadaver_tme' / 'camera.yaml'}: left: fx and fy must be positive" in out


def test_render_cache_folder_that_is_a_file(example):
    from tipseg.data.render_cache import CACHE_DIR_NAME, RenderCache

    (example / CACHE_DIR_NAME).write_text("not a folder")
    cache = RenderCache(read_dataset(example))
    with pytest.raises(TipsegError, match=r"\.tipseg-cache is a file, not a folder\); remove it, or give another cache folder"):
        cache.labels(P, 0)
