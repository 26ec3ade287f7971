"""EndoVis 2017-style part masks -> an image-only dataset in our format (``tipseg import endovis``).

The challenge's release layout, one procedure per ``instrument_dataset_N``::

    SRC/instrument_dataset_1/left_frames/frame000.png           1920x1080 RGB (content: the 1280x1024 centre)
    SRC/instrument_dataset_1/right_frames/frame000.png          optional
    SRC/instrument_dataset_1/ground_truth/<Instrument>_labels/frame000.png
                                                                one mask per instrument: shaft 10, wrist 20,
                                                                claspers 30, 0 elsewhere

Each instrument folder becomes an instance (``group_id`` = its index in name order) and its values map to
our parts: shaft 10 -> base 1, wrist 20 -> wrist 2, claspers 30 -> tip 3 (docs/data-format.md). Where two
instruments overlap, the higher part wins. ``Other_labels`` (non-robotic tools in the release) is not a
robotic instrument with parts and is skipped, and said so. Every other folder of ``ground_truth/`` is an
instrument, with or without the ``_labels`` suffix (the release has both). The test release's
``ground_truth/PartsSegmentation/`` (one combined mask per frame: shaft 30, wrist 100, claspers 255) is read
instead where it exists. Frames whose size is 1920x1080 are cropped to
the 1280x1024 centre (``crop=False`` keeps them whole).

The release has no kinematics, timestamps or intrinsics: the procedures are image-only (no kinematics.csv),
frames get ``index / fps`` as timestamps, and camera.yaml holds nominal intrinsics (fx = fy = width, centre
at the middle) unless a camera.yaml is given. Written by hand: no maintained reader of this layout exists.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tipseg.errors import DataFormatError, TipsegError
from tipseg.geometry import PinholeCamera
from tipseg.parts import ENDOVIS_PARTS

FULL_HD = (1920, 1080)
#: The 1280x1024 content of a 1920x1080 EndoVis 2017 frame: x0, y0, width, height.
CONTENT_BOX = (320, 28, 1280, 1024)
#: ground_truth/ folders that are not a robotic instrument with parts (by instrument name): skipped, and said so.
SKIPPED_INSTRUMENTS = ("Other",)
#: The test release's ground_truth/ holds combined masks instead: PartsSegmentation/ (shaft 30, wrist 100,
#: claspers 255, and 60 for a tool without parts, read as background like Other_labels), beside
#: BinarySegmentation/ and TypeSegmentation/ (no parts: skipped).
TEST_PARTS_FOLDER = "PartsSegmentation"
_ENDOVIS_NAMES = {0: "a tool without parts", 1: "shaft", 2: "wrist", 3: "claspers"}  #: our part id -> the release's word
ENDOVIS_TEST_PARTS = {30: ENDOVIS_PARTS[10], 100: ENDOVIS_PARTS[20], 255: ENDOVIS_PARTS[30], 60: 0}
_FRAME = re.compile(r"^frame(\d+)\.png$")


@dataclass
class EndoVisImport:
    root: Path
    procedures: dict[str, int] = field(default_factory=dict)  #: frames written per procedure
    instruments: dict[str, list[str]] = field(default_factory=dict)  #: instrument folders per procedure
    notes: list[str] = field(default_factory=list)


def instrument_name(folder: Path) -> str:
    """The instrument a ground_truth/ folder holds: ``Left_Prograsp_Forceps_labels`` -> ``Left_Prograsp_Forceps``
    (the release names most folders so, a few without the suffix)."""
    return folder.name.removesuffix("_labels")


def find_procedures(src: Path) -> list[Path]:
    """The ``instrument_dataset_*`` folders of ``src`` (or ``src`` itself if it is one), in number order."""
    src = Path(src)
    if not src.is_dir():
        raise TipsegError("is not a folder (expected an EndoVis release with instrument_dataset_N/ folders)", src)
    if (src / "left_frames").is_dir():
        return [src]
    found = sorted((p for p in src.iterdir() if p.is_dir() and (p / "left_frames").is_dir()),
                   key=lambda p: (int(m.group(1)) if (m := re.search(r"(\d+)$", p.name)) else 1 << 30, p.name))
    if not found:
        raise TipsegError("no instrument_dataset_N/left_frames/ folder here (the EndoVis 2017 release layout: "
                          "instrument_dataset_N/left_frames/frameNNN.png and "
                          "instrument_dataset_N/ground_truth/<Instrument>_labels/frameNNN.png)", src)
    return found


def read_part_mask(path: Path, size: tuple[int, int], values: dict[int, int] = ENDOVIS_PARTS) -> np.ndarray:
    """One instrument's EndoVis mask (values 0/10/20/30, or those of ``values``) -> our part ids 0..3 (uint8)."""
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DataFormatError("cannot read this mask", path)
    if m.ndim == 3:  # some copies are saved as RGB with equal channels
        if not (np.array_equal(m[..., 0], m[..., 1]) and np.array_equal(m[..., 0], m[..., 2])):
            raise DataFormatError("colour mask: expected one channel with values 0, 10, 20, 30", path)
        m = m[..., 0]
    if (m.shape[1], m.shape[0]) != size:
        raise DataFormatError(f"mask is {m.shape[1]}x{m.shape[0]} but its frame is {size[0]}x{size[1]}", path)
    bad = sorted(set(np.unique(m).tolist()) - {0} - set(values))
    if bad:
        names = ", ".join(f"{v} ({_ENDOVIS_NAMES[ours]})" for v, ours in values.items())
        raise DataFormatError(f"unexpected mask value(s) {bad}; accepted: 0 (background), {names}", path)
    lut = np.zeros(256, np.uint8)
    for v, ours in values.items():
        lut[v] = ours
    return lut[m]


def _crop(img: np.ndarray, crop: bool) -> np.ndarray:
    if crop and (img.shape[1], img.shape[0]) == FULL_HD:
        x, y, w, h = CONTENT_BOX
        return img[y:y + h, x:x + w]
    return img


def import_endovis(src: str | Path, out: str | Path, *, fps: float = 1.0, crop: bool = True,
                   camera: PinholeCamera | None = None, name: str | None = None, overwrite: bool = False,
                   progress: bool | None = None) -> EndoVisImport:
    """Write the EndoVis release at ``src`` as an image-only dataset at ``out``; see the module docstring."""
    from tipseg.data.writer import DatasetWriter
    from tipseg.progress import track

    if fps <= 0:
        raise TipsegError(f"--fps must be positive, got {fps}")
    folders = find_procedures(Path(src))
    result = EndoVisImport(Path(out))
    with DatasetWriter(out, name or Path(out).name, {}, overwrite=overwrite,
                       meta={"imported_from": "endovis2017", "source": str(Path(src).resolve()), "fps": fps,
                             "cropped_to_content": crop}) as writer:
        for folder in folders:
            frames = sorted((p for p in (folder / "left_frames").iterdir() if _FRAME.match(p.name)),
                            key=lambda p: int(_FRAME.match(p.name).group(1)))
            if not frames:
                raise TipsegError("no frameNNN.png files in left_frames/", folder / "left_frames")
            gt = folder / "ground_truth"
            # every folder of ground_truth/ is one instrument's masks: most end in _labels, but the release's
            # video 6 has Prograsp_Forceps/ and video 7 Left_Bipolar_Forceps/ and Right_Vessel_Sealer/
            inst_dirs = sorted(p for p in gt.iterdir() if p.is_dir()) if gt.is_dir() else []
            values = ENDOVIS_PARTS
            if (gt / TEST_PARTS_FOLDER).is_dir():  # the test release: one combined part mask per frame
                skipped = [p for p in inst_dirs if p.name != TEST_PARTS_FOLDER]
                inst_dirs, values = [gt / TEST_PARTS_FOLDER], ENDOVIS_TEST_PARTS
            else:
                skipped = [p for p in inst_dirs if instrument_name(p) in SKIPPED_INSTRUMENTS]
                inst_dirs = [p for p in inst_dirs if instrument_name(p) not in SKIPPED_INSTRUMENTS]
            if skipped:
                result.notes.append(f"{folder.name}: skipped {', '.join(p.name for p in skipped)} (no robotic parts)")
            if not inst_dirs:
                result.notes.append(f"{folder.name}: no ground_truth/<Instrument>_labels/ folders: frames without labels")
            first = _crop(_read_rgb(frames[0]), crop)
            h, w = first.shape[:2]
            cam = camera or PinholeCamera(float(w), float(w), w / 2.0, h / 2.0, w, h)
            if (cam.width, cam.height) != (w, h):
                raise TipsegError(f"the camera is {cam.width}x{cam.height} but the (cropped) frames are {w}x{h}", frames[0])
            has_right = (folder / "right_frames").is_dir()
            pw = writer.procedure(folder.name, cam, cam if has_right else None, image_only=True)
            for k, path in enumerate(track(frames, f"import {folder.name}", enabled=progress)):
                raw = _read_rgb(path)
                size = (raw.shape[1], raw.shape[0])
                left = _crop(raw, crop)
                if left.shape[:2] != (h, w):
                    raise DataFormatError(f"frame is {left.shape[1]}x{left.shape[0]}, the first frame {w}x{h}", path)
                right = None
                if has_right:
                    rpath = folder / "right_frames" / path.name
                    if not rpath.is_file():
                        raise DataFormatError(f"no right frame {path.name} beside the left one", rpath)
                    right = _crop(_read_rgb(rpath), crop)
                labels = instances = None
                if inst_dirs:
                    labels = np.zeros((h, w), np.uint8)
                    instances = np.full((h, w), -1, np.int16)
                    for arm, d in enumerate(inst_dirs):
                        mpath = d / path.name
                        if not mpath.is_file():
                            raise DataFormatError(f"no mask for {path.name} (every instrument folder needs one per frame)",
                                                  mpath)
                        part = _crop(read_part_mask(mpath, size, values), crop)
                        win = part > labels
                        labels[win] = part[win]
                        instances[win] = arm
                pw.add_frame(int(_FRAME.match(path.name).group(1)), k / fps, left, right, labels, instances)
            result.procedures[folder.name] = len(frames)
            result.instruments[folder.name] = [instrument_name(d) for d in inst_dirs]
    return result


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataFormatError("cannot read this image", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
