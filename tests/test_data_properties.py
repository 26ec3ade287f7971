"""Property-based tests (hypothesis) of the dataset readers.

* LabelMe: label map -> polygons -> label map keeps every part and instance (with a component of at
  least 2x2 px; a lone pixel has no polygon), and differs only on the outlines of the original (the
  simplification moves points by at most 0.3 px).
* Every reader fed mutated bytes of a valid file (bytes flipped, inserted, deleted, the file cut short)
  either reads it or raises a :class:`~tipseg.errors.TipsegError` (one line naming the file), never
  another exception; with a collecting log (``tipseg validate``) it never raises.

Deterministic: ``derandomize=True`` (a fixed seed) and no example database.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tipseg.data import ProblemLog, label_map_to_labelme, labelme_to_label_map
from tipseg.data.example import write_example_dataset
from tipseg.data.format import (
    read_camera_yaml,
    read_dataset,
    read_frames_csv,
    read_image,
    read_mask,
    read_static_camera,
)
from tipseg.data.kinematics import read_kinematics
from tipseg.errors import TipsegError

P = "porcine_distal_gastrectomy"
SETTINGS = settings(max_examples=50, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------------------
# LabelMe round trip
# ---------------------------------------------------------------------------------------------------
@st.composite
def label_maps(draw):
    """Rectangles and discs of parts 1..3 and instances -1..2 (each at least 3 px across), painted in order."""
    h, w = draw(st.integers(12, 40)), draw(st.integers(12, 40))
    labels = np.zeros((h, w), np.uint8)
    instances = np.full((h, w), -1, np.int64)
    for _ in range(draw(st.integers(1, 5))):
        lid, inst = draw(st.integers(1, 3)), draw(st.integers(-1, 2))
        m = np.zeros((h, w), np.uint8)
        if draw(st.booleans()):
            x0, y0 = draw(st.integers(0, w - 3)), draw(st.integers(0, h - 3))
            x1, y1 = draw(st.integers(x0 + 2, w - 1)), draw(st.integers(y0 + 2, h - 1))
            m[y0:y1 + 1, x0:x1 + 1] = 1
        else:
            cv2.circle(m, (draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1))), draw(st.integers(2, 8)), 1, -1)
        labels[m > 0], instances[m > 0] = lid, inst
    instances[labels == 0] = -1
    return labels, instances


def _outline(labels: np.ndarray, instances: np.ndarray) -> np.ndarray:
    """Pixels within 1 px (8-neighbourhood) of a change of part or instance, or of the image border."""
    key = labels.astype(np.int64) * 16 + instances + 1
    pad = np.pad(key, 1, mode="constant", constant_values=-1)
    h, w = key.shape
    near = np.zeros((h, w), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != key
    return near


@SETTINGS
@given(label_maps())
def test_labelme_round_trip_changes_only_outlines(sample):
    labels, instances = sample
    h, w = labels.shape
    doc = label_map_to_labelme(labels, instances, "../left/x.png", h, w, min_area=1)
    back, back_inst = labelme_to_label_map(doc, h, w)
    diff = (back != labels) | (back_inst != instances)
    assert not (diff & ~_outline(labels, instances)).any(), "a pixel away from every outline changed"
    for lid in range(1, 4):  # every part and instance with a component of >= 4 px (2x2) is still there
        for inst in np.unique(instances[labels == lid]):
            m = ((labels == lid) & (instances == inst)).astype(np.uint8)
            if cv2.connectedComponentsWithStats(m, connectivity=8)[2][1:, cv2.CC_STAT_AREA].max() >= 4:
                assert ((back == lid) & (back_inst == inst)).any(), (lid, inst)


@SETTINGS
@given(label_maps())
def test_labelme_round_trip_is_stable(sample):
    """Writing the read-back map again gives the same map (no drift on repeated round trips)."""
    labels, instances = sample
    h, w = labels.shape
    once = labelme_to_label_map(label_map_to_labelme(labels, instances, "x.png", h, w, min_area=1), h, w)
    twice = labelme_to_label_map(label_map_to_labelme(*once, "x.png", h, w, min_area=1), h, w)
    assert np.mean(once[0] != twice[0]) <= 0.02


# ---------------------------------------------------------------------------------------------------
# every reader fed mutated bytes
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_example_dataset(tmp_path_factory.mktemp("props") / "ex", procedures=(P,), n_frames=1,
                                 width=48, height=36)


@pytest.fixture(scope="module")
def work(pristine, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("props-work") / "ex"
    shutil.copytree(pristine, root)
    return root


@st.composite
def mutations(draw):
    """A list of (kind, position in [0, 1), byte) edits."""
    kinds = st.sampled_from(["flip", "insert", "delete", "truncate", "replace"])
    return draw(st.lists(st.tuples(kinds, st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1,
                         max_size=6))


def mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for kind, pos, byte in ops:
        i = int(pos * len(b)) if b else 0
        if kind == "flip" and b:
            b[i] ^= 1 << (byte % 8)
        elif kind == "insert":
            b[i:i] = bytes([byte]) * (1 + byte % 7)
        elif kind == "delete" and b:
            del b[i:i + 1 + byte % 40]
        elif kind == "truncate":
            del b[i:]
        elif kind == "replace" and b:
            b[i] = byte
    return bytes(b)


READERS = {
    "labels/000000.json": lambda root, path, log: labelme_to_label_map(path, 36, 48, dataset_root=root, log=log,
                                                                        arms=("psm1", "psm2")),
    "kinematics.csv": lambda root, path, log: read_kinematics(path, ("large_needle_driver", "maryland_bipolar_forceps"),
                                                              log),
    "frames.csv": lambda root, path, log: read_frames_csv(path, path.parent, root, log),
    "camera.yaml": lambda root, path, log: (read_camera_yaml(path, log), read_static_camera(path, log)),
    "../dataset.yaml": lambda root, path, log: read_dataset(root, log),
    "left/000000.png": lambda root, path, log: read_image(path, (48, 36)),
    "masks/000000.png": lambda root, path, log: read_mask(path, (48, 36), max_value=3),
}


@pytest.mark.parametrize("rel", list(READERS))
def test_readers_fed_mutated_bytes_raise_only_tipseg_errors(pristine, work, rel):
    original = (pristine / P / rel).read_bytes()
    path = work / P / rel
    read = READERS[rel]

    @settings(SETTINGS, max_examples=60)
    @given(mutations())
    def check(ops):
        path.write_bytes(mutate(original, ops))
        try:
            read(work, path, ProblemLog(collect=False))
        except TipsegError as err:
            assert "\n" not in str(err) and err.where, str(err)
        if not rel.endswith(".png"):  # a collecting log records and goes on, never raises
            read(work, path, ProblemLog(collect=True))

    try:
        check()
    finally:
        path.write_bytes(original)


# ---------------------------------------------------------------------------------------------------
# every reader fed well-formed files with values of any type
# ---------------------------------------------------------------------------------------------------
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**12, 10**12) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@st.composite
def odd_documents(draw, base: dict):
    """``base`` with some of its values (top level, or of a nested mapping / first list item) replaced."""
    import copy

    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 4))):
        target = doc
        key = draw(st.sampled_from(sorted(target)))
        while isinstance(target[key], (dict, list)) and target[key] and draw(st.booleans()):
            target = target[key]
            if isinstance(target, list):
                key = draw(st.integers(0, len(target) - 1))
            else:
                key = draw(st.sampled_from(sorted(target)))
        target[key] = draw(JSON_VALUES)
    return doc


@pytest.mark.parametrize("rel", ["labels/000000.json", "camera.yaml", "../dataset.yaml"])
def test_readers_fed_odd_values_raise_only_tipseg_errors(pristine, work, rel):
    import json

    import yaml

    original = (pristine / P / rel).read_bytes()
    path = work / P / rel
    is_json = rel.endswith(".json")
    base = json.loads(original) if is_json else yaml.safe_load(original)
    read = READERS[rel]

    @settings(SETTINGS, max_examples=80)
    @given(odd_documents(base))
    def check(doc):
        text = json.dumps(doc) if is_json else yaml.safe_dump(doc)
        path.write_text(text)
        try:
            read(work, path, ProblemLog(collect=False))
        except TipsegError as err:
            assert "\n" not in str(err) and err.where, str(err)
        read(work, path, ProblemLog(collect=True))

    try:
        check()
    finally:
        path.write_bytes(original)
