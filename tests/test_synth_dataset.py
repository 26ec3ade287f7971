"""A generated `tiny` dataset: format, label/mask round trip, determinism, kinematics deviation."""

from __future__ import annotations

import filecmp
import shutil

import numpy as np
import pytest
import yaml

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data import labelme_to_label_map, read_dataset, validate_dataset
from tipseg.data.fingerprint import dataset_fingerprint, dataset_identity, generator_version
from tipseg.overlap import iou
from tipseg.synth.agreement import dataset_agreement
from tipseg.synth.generator import GENERATOR_VERSION, generate

TINY = SYNTH_PRESETS["tiny"]


def _cfg(**kw) -> SynthConfig:
    d = TINY.model_dump()
    for k, v in kw.items():
        if k == "deviation_scale":
            d["deviation"] = {**d["deviation"], "scale": v}
        else:
            d[k] = v
    return load_config(SynthConfig, d)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "tiny"
    report = generate(root, _cfg(workers=1), progress=False)
    return root, report


def test_format_reads_back_and_validates(tiny):
    root, report = tiny
    ds = read_dataset(root)
    assert list(ds.procedures) == sorted(TINY.procedures)
    assert report.frames == TINY.frames_per_procedure * len(TINY.procedures)
    assert all(v.startswith("builtin:") for v in ds.instruments.values())
    assert validate_dataset(root).ok
    for proc in ds.procedures.values():
        assert len(proc.frames) == TINY.frames_per_procedure
        assert proc.camera_right is not None and proc.T_left_right is not None
        assert abs(proc.T_left_right[0, 3] - TINY.baseline_mm * 1e-3) < 1e-12  # right camera 4.5 mm along +x
        times = np.array([f.timestamp_s for f in proc.frames])
        gaps = np.diff(times)
        assert np.all(np.abs(gaps / 2.0 - np.round(gaps / 2.0)) < 1e-6) and np.all(gaps >= 2.0)  # 0.5 fps slots
        fr = proc.load_frame(0)
        assert fr.left.shape == (TINY.height, TINY.width, 3) and fr.right.shape == fr.left.shape
        assert not np.array_equal(fr.left, fr.right)  # a real second eye
        kin = fr.kinematics
        assert set(kin.arms) >= {"psm1", "psm2"} and all(a.jaw is not None for a in kin.arms.values())
        assert abs(kin.timestamp_s - fr.timestamp_s) <= 0.1 + 1e-9  # 5 Hz rows
        lo, hi = proc.kinematics.time_range
        assert lo == 0.0 and hi >= times[-1]


def test_the_generator_version_is_in_dataset_yaml_and_read_back(tiny, tmp_path):
    root, _ = tiny
    meta = yaml.safe_load((root / "dataset.yaml").read_text())["meta"]
    assert meta["generator_version"] == GENERATOR_VERSION
    assert dataset_identity(read_dataset(root)) == {"dataset_fingerprint": dataset_fingerprint(read_dataset(root)),
                                                   "generator_version": GENERATOR_VERSION}
    older = tmp_path / "older"  # written before versions were recorded: None, not a guess
    shutil.copytree(root, older)
    doc = yaml.safe_load((older / "dataset.yaml").read_text())
    del doc["meta"]["generator_version"]
    (older / "dataset.yaml").write_text(yaml.safe_dump(doc))
    assert generator_version(read_dataset(older)) is None


def test_labels_and_masks_agree_and_every_frame_shows_an_instrument(tiny):
    root, _ = tiny
    ds = read_dataset(root)
    for proc in ds.procedures.values():
        cam = proc.camera_left
        for i, rec in enumerate(proc.frames):
            exact, arms = proc.load_mask(i)
            assert (exact > 0).any()
            labels, inst = labelme_to_label_map(rec.label, cam.height, cam.width)
            for k in (1, 2, 3):
                if (exact == k).sum() > 30:  # polygons of tiny regions are coarse
                    assert iou(labels == k, exact == k) > 0.8, (proc.name, i, k)
            both = (labels > 0) & (exact > 0)
            assert np.mean(inst[both] == arms[both]) > 0.97


def test_same_seed_same_bytes_any_workers_other_seed_differs(tiny, tmp_path):
    root, _ = tiny
    again = tmp_path / "again"
    generate(again, _cfg(workers=2), progress=False)
    cmp = filecmp.dircmp(root, again)

    def differing(c):
        out = list(c.diff_files) + c.left_only + c.right_only
        for sub in c.subdirs.values():
            out += differing(sub)
        return out

    assert differing(cmp) == ["dataset.yaml"]  # only the provenance (time, commit, workers) differs
    a, b = (yaml.safe_load((r / "dataset.yaml").read_text()) for r in (root, again))
    a["meta"].pop("provenance"), b["meta"].pop("provenance")
    assert a == b
    other = tmp_path / "other"
    generate(other, _cfg(workers=1, seed=1, procedures=("cadaver_tme",), frames_per_procedure=1), progress=False)
    assert not filecmp.cmp(root / "cadaver_tme/left/000000.png", other / "cadaver_tme/left/000000.png", shallow=False)


def test_deviation_shifts_rendered_masks_and_scale_zero_removes_it(tiny, tmp_path):
    root, _ = tiny
    exact = tmp_path / "exact"
    generate(exact, _cfg(workers=1, deviation_scale=0.0), progress=False)
    deviated = dataset_agreement(root)
    perfect = dataset_agreement(exact)
    for name in deviated:
        assert perfect[name]["tip_iou_mean"] > 0.7  # the renderer decimates and ignores tissue occlusion
        assert deviated[name]["tip_iou_mean"] < perfect[name]["tip_iou_mean"] - 0.2
        assert deviated[name]["tip_offset_px_median"] > 2 * (perfect[name]["tip_offset_px_median"] or 0.0) + 2
    # scale 0 changes only the kinematics, not the images
    assert filecmp.cmp(root / "cadaver_tme/left/000001.png", exact / "cadaver_tme/left/000001.png", shallow=False)


#: The numeric libraries whose versions fix a seed's bytes (with the CPU: see below), as pinned in
#: constraints.txt, which `make setup` installs with.
BYTE_DEFINING = ("numpy", "scipy", "pillow", "opencv-python-headless", "open3d-cpu")


def test_the_byte_defining_libraries_are_the_pinned_versions():
    """On 2026-12-16 a fresh machine's unpinned install gave `small` another dataset fingerprint than the one
    the committed benchmark runs were made on, so their results could no longer be extended. A recorded hash
    of the `tiny` bytes used to guard that, but the bytes also depend on the CPU (OpenBLAS picks its kernels
    per CPU: on 2026-12-17's Intel Xeon with AVX-512, tiny seed 0 hashed fce3b96afd7f5ebd with its own
    kernels, 9ea6b551735ea5ab with OPENBLAS_CORETYPE=Haswell or Zen, 5a5c6324dc2f2815 with Sandybridge,
    and none gave the 363fe39e559a44e3 recorded on 2026-12-16's machine; docs/synthetic-data.md), so that
    test failed on every other CPU. What it guarded is checked here instead: the pinned versions."""
    from importlib.metadata import PackageNotFoundError, version
    from pathlib import Path

    pins = {}
    for line in (Path(__file__).resolve().parents[1] / "constraints.txt").read_text().splitlines():
        name, _, ver = line.partition("==")
        if ver:
            pins[name.strip().lower()] = ver.strip()
    wrong = {}
    for pkg in BYTE_DEFINING:
        try:
            have = version(pkg)
        except PackageNotFoundError:
            have = None
        if have != pins.get(pkg):
            wrong[pkg] = (have, pins.get(pkg))
    assert not wrong, (f"installed (have, pinned) differ: {wrong}; the synthetic bytes and dataset fingerprints "
                       "will differ from the committed ones (install with `make setup`, which applies constraints.txt)")


#: The `tiny` bytes (seed 0; sha256, first 16 hex digits, of every file but dataset.yaml), with constraints.txt's
#: versions, on every CPU (generator version 4.1 rounds kinematics.csv, the one file whose bytes depended on the
#: OpenBLAS kernels). Update it deliberately, and say in the commit that committed benchmark runs on regenerated
#: data start over. (Version 4 gave 59f38d68c2b0ea25 on SkylakeX kernels and 7a51db4320ebde09 on Haswell/Zen.)
TINY_BYTES = "1967856e82cb5188"


def _tree_hash(root) -> str:
    import hashlib

    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "dataset.yaml":
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def test_tiny_bytes_are_the_recorded_ones(tiny):
    """A change of the generator or of a numeric library that alters a seed's bytes fails here, on any CPU
    (docs/synthetic-data.md, "Determinism")."""
    root, _ = tiny
    got = _tree_hash(root)
    assert got == TINY_BYTES, (f"the tiny bytes are {got}, recorded {TINY_BYTES}: the generator or a numeric "
                               "library changed (install with `make setup`, which applies constraints.txt)")


def test_bytes_do_not_depend_on_the_blas_kernels(tmp_path):
    """The same seed on OpenBLAS's Sandybridge kernels (forced; other last bits in every matrix product) and on
    the machine's own gives the same files: version 4's kinematics.csv differed there."""
    import os
    import subprocess
    import sys

    roots = []
    for kernels in (None, "Sandybridge"):
        env = dict(os.environ)
        env.pop("OPENBLAS_CORETYPE", None)
        if kernels:
            env["OPENBLAS_CORETYPE"] = kernels
        root = tmp_path / (kernels or "own")
        subprocess.run([sys.executable, "-c", "from tipseg.cli import main; main()", "synth", str(root), "--preset", "tiny", "-p",
                        "porcine_distal_gastrectomy", "--frames", "2", "--workers", "1"], env=env, check=True,
                       capture_output=True)
        roots.append(root)
    assert _tree_hash(roots[0]) == _tree_hash(roots[1])
