"""LabelMe JSON <-> part label maps, without the labelme package.

A label file holds polygon shapes labelled ``base``, ``wrist`` or ``tip`` (label ids 1, 2, 3; 0 is
background) with ``group_id`` = the arm index (the instance; ``null`` when unknown).

**Holes.** LabelMe polygons have no holes, so a hole is written as its own polygon with the same
``label`` and ``group_id`` and ``"flags": {"hole": true}``, placed right after the outer polygon it
cuts. The hole polygon outlines the *hole's* pixels (not the object's inner border), so rasterising
is: fill the outer polygon, then clear each of its hole polygons, then paint the result. A hole only
cuts its own outer polygon, so another part or an island lying inside the hole survives whichever
order the shapes come in. A reader that ignores the flag (the labelme tool) shows the hole filled.

**Writing** (:func:`label_map_to_labelme`): for each part and instance, connected components
(8-connectivity) smaller than ``min_area`` pixels are dropped, each component's outer contour is
traced with ``cv2.findContours`` and its holes are traced as the contours of (filled outer AND NOT
component). Holes below ``min_area`` are filled. Contours are simplified with
``cv2.approxPolyDP`` (``epsilon`` pixels). Points are pixel coordinates (x = column, y = row) of pixel
centres, as labelme's own rasteriser uses them.

**Reading** (:func:`labelme_to_label_map`) rasterises with ``cv2.fillPoly`` (sub-pixel points via
fixed point, boundary pixels included); later shapes are painted over earlier ones.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from tipseg.data.problems import ProblemLog, inside, read_mapping, strict
from tipseg.parts import PART_IDS, PART_NAMES

LABELME_VERSION = "5.2.1"
#: Components (and holes) smaller than this many pixels are dropped when writing.
MIN_AREA_PX = 4
#: Douglas-Peucker tolerance in pixels. 0.3 keeps every polygon within 0.3 px of the traced contour
#: (about half the points of the raw contour); 0.5 already shrinks thin jaws by ~5% IoU.
SIMPLIFY_EPSILON_PX = 0.3
_SHIFT = 4  # fixed-point bits for cv2.fillPoly


# ---------------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------------
def _polygon(contour: np.ndarray, offset: tuple[int, int], epsilon: float) -> list[list[float]] | None:
    """Simplified closed polygon of a contour as [[x, y], ...] in image coordinates; None if < 3 points."""
    pts = contour
    if epsilon > 0:
        simple = cv2.approxPolyDP(contour, epsilon, True)
        if len(simple) >= 3:
            pts = simple
    if len(pts) < 3:
        return None
    pts = pts.reshape(-1, 2) + np.asarray(offset)
    return [[float(x), float(y)] for x, y in pts]


def _shape(label: str, points, group_id: int | None, hole: bool) -> dict:
    return {"label": label, "points": points, "group_id": group_id, "description": "",
            "shape_type": "polygon", "flags": {"hole": True} if hole else {}, "mask": None}


def _component_shapes(mask: np.ndarray, label: str, group_id: int | None, min_area: int, epsilon: float) -> list[dict]:
    """Outer + hole polygons of every component of a binary mask."""
    shapes = []
    n, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < min_area:
            continue
        # crop with a 1-pixel margin so contours never touch the crop border
        x0, y0 = max(x - 1, 0), max(y - 1, 0)
        x1, y1 = min(x + w + 1, mask.shape[1]), min(y + h + 1, mask.shape[0])
        m = (comp[y0:y1, x0:x1] == k).astype(np.uint8)
        outers, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outer = max(outers, key=len)  # one component -> one external contour
        poly = _polygon(outer, (x0, y0), epsilon)
        if poly is None:
            continue
        shapes.append(_shape(label, poly, group_id, hole=False))
        filled = np.zeros_like(m)
        cv2.fillPoly(filled, [outer], 1)
        holes = (filled & (1 - m)).astype(np.uint8)
        if not holes.any():
            continue
        hn, hcomp, hstats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
        for j in range(1, hn):
            if hstats[j, cv2.CC_STAT_AREA] < min_area:
                continue
            hc, _ = cv2.findContours((hcomp == j).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            hpoly = _polygon(max(hc, key=len), (x0, y0), epsilon)
            if hpoly is not None:
                shapes.append(_shape(label, hpoly, group_id, hole=True))
    return shapes


def label_map_to_labelme(labels: np.ndarray, instances: np.ndarray | None, image_path: str, height: int,
                         width: int, *, min_area: int = MIN_AREA_PX, epsilon: float = SIMPLIFY_EPSILON_PX) -> dict:
    """A LabelMe document (dict) with the polygons of a part label map.

    ``labels``: (H, W) ints in 0..3; ``instances``: (H, W) ints, -1 = none (``group_id: null``), else the
    arm index (``group_id``); None = no instances. ``image_path`` goes to ``imagePath`` as given
    (relative to the JSON file). Raises :class:`ValueError` for arrays of the wrong shape or values.
    """
    labels = np.asarray(labels)
    if labels.shape != (height, width):
        raise ValueError(f"labels have shape {labels.shape}, expected ({height}, {width})")
    if labels.size and (labels.min() < 0 or labels.max() > 3):
        raise ValueError(f"labels must be in 0..3, got {labels.min()}..{labels.max()}")
    if instances is None:
        instances = np.full(labels.shape, -1, dtype=np.int64)
    instances = np.asarray(instances)
    if instances.shape != labels.shape:
        raise ValueError(f"instances have shape {instances.shape}, labels {labels.shape}")
    shapes = []
    for lid, name in PART_NAMES.items():
        part = labels == lid
        if not part.any():
            continue
        for inst in np.unique(instances[part]):
            if inst < -1:
                raise ValueError(f"instance ids must be >= -1, got {inst}")
            m = (part & (instances == inst)).astype(np.uint8)
            shapes += _component_shapes(m, name, None if inst == -1 else int(inst), min_area, epsilon)
    return {"version": LABELME_VERSION, "flags": {}, "shapes": shapes, "imagePath": str(image_path),
            "imageData": None, "imageHeight": int(height), "imageWidth": int(width)}


def write_labelme(path: str | Path, doc: dict) -> None:
    """Write a LabelMe document: one line per top-level key and per shape (compact, still diffable)."""
    lines = []
    for k, v in doc.items():
        if k == "shapes":
            body = ",\n".join("  " + json.dumps(s, separators=(",", ":")) for s in v)
            lines.append(f' "shapes": [\n{body}\n ]' if v else ' "shapes": []')
        else:
            lines.append(f" {json.dumps(k)}: {json.dumps(v)}")
    Path(path).write_text("{\n" + ",\n".join(lines) + "\n}\n")


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------
def read_labelme(path: str | Path, log: ProblemLog | None = None) -> dict | None:
    """Parse a LabelMe JSON file (None after a recorded problem in a collecting log)."""
    return read_mapping(path, json.loads, (json.JSONDecodeError,), "JSON", strict() if log is None else log)


def check_image_path(image_path, json_path: Path, dataset_root: Path, log: ProblemLog) -> None:
    """``imagePath`` (relative to the JSON's folder) must stay inside ``dataset_root``."""
    if not isinstance(image_path, str) or not image_path:
        log.report(f"imagePath must be a non-empty string, got {image_path!r}", json_path)
        return
    if not inside(json_path.parent / image_path, dataset_root):
        log.report(f"imagePath {image_path!r} escapes the dataset folder {dataset_root} (or is not a valid path)",
                   json_path)


def _points(raw, where_shape: str, path, log: ProblemLog) -> np.ndarray | None:
    if not isinstance(raw, list):
        log.report(f"{where_shape}: points must be a list of [x, y]", path)
        return None
    try:
        pts = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError):
        log.report(f"{where_shape}: points must be a list of [x, y] numbers", path)
        return None
    if pts.ndim != 2 or pts.shape[1] != 2:
        log.report(f"{where_shape}: points must be a list of [x, y] pairs", path)
        return None
    if len(pts) < 3:
        log.report(f"{where_shape}: a polygon needs at least 3 points, got {len(pts)}", path)
        return None
    if not np.isfinite(pts).all():
        log.report(f"{where_shape}: points are not all finite numbers", path)
        return None
    return pts


def _far_outside(pts: np.ndarray, height: int, width: int) -> str | None:
    """A problem when a point lies more than one image size outside the image (None when all are near it).

    Points a little outside are normal (an annotator drags past the border) and are clipped; points further
    out are coordinates of another image or a broken export (and near 1e8 px they overflow the fill)."""
    far = ((pts[:, 0] < -width) | (pts[:, 0] > 2 * width) | (pts[:, 1] < -height) | (pts[:, 1] > 2 * height))
    if not far.any():
        return None
    k = int(np.flatnonzero(far)[0])
    return (f"point {k} ({pts[k, 0]:.6g}, {pts[k, 1]:.6g}) is far outside the {width}x{height} image (points may lie "
            f"at most one image size outside it, x in [{-width}, {2 * width}], y in [{-height}, {2 * height}]): "
            "coordinates of another image size?")


def _label_hint(name) -> str:
    if isinstance(name, str):
        near = name.strip().lower()
        if near in PART_IDS:
            return (f"; did you mean {near!r}? (labels are matched exactly: other case or surrounding spaces "
                    "are not repaired)")
    return ""


def check_image_data(data, json_path, height: int, width: int, log: ProblemLog) -> None:
    """``imageData`` (optional, base64 of the image file) must decode to an image of the camera's size.

    tipseg reads the frame from frames.csv, never from here, but an ``imageData`` that does not decode or
    shows an image of another size means the file is broken or belongs to another image."""
    if data is None:
        return
    import base64
    import binascii

    where = "imageData"
    if not isinstance(data, str):
        log.report(f"{where} must be null or a base64 string, got {type(data).__name__}", json_path)
        return
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as err:
        log.report(f"{where} is not valid base64 ({err}); set it to null (tipseg reads the image from frames.csv)",
                   json_path)
        return
    try:
        img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED) if raw else None
    except cv2.error:
        img = None
    if img is None:
        log.report(f"{where} ({len(raw)} bytes) does not decode as an image; set it to null (tipseg reads the image "
                   "from frames.csv)", json_path)
    elif img.shape[:2] != (height, width):
        log.report(f"{where} holds a {img.shape[1]}x{img.shape[0]} image, the frame is {width}x{height}: "
                   "the label file of another image?", json_path)


def _fill(mask: np.ndarray, pts: np.ndarray, value: int, origin: tuple[int, int]) -> None:
    fixed = np.round((pts - np.asarray(origin)) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(mask, [fixed], value, lineType=cv2.LINE_8, shift=_SHIFT)


def labelme_to_label_map(source: str | Path | dict, height: int, width: int, *, dataset_root: str | Path | None = None,
                         log: ProblemLog | None = None, arms: tuple[str, ...] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise a LabelMe file or dict into ``(labels uint8 (H, W), instances int64 (H, W))``.

    ``instances`` is the shape's ``group_id`` (-1 where unlabelled or ``group_id`` is null). With
    ``dataset_root`` (and a file ``source``) the ``imagePath`` must stay inside it. With ``arms`` (the
    procedure's arm names) every ``group_id`` must index them. Bad shapes raise :class:`DataFormatError`
    naming the file and the shape index (strict log), or are recorded and skipped (collecting log).
    The one LabelMe check: loading (render, train) and ``tipseg validate`` both call it.

    Refused: unknown labels (exact match; other case or spaces get a hint, no repair), a polygon with a
    point more than one image size outside the image, and a polygon that covers no pixel of the image
    (entirely outside it). Polygons partly outside are clipped to the image.
    """
    log = strict() if log is None else log
    labels = np.zeros((height, width), dtype=np.uint8)
    instances = np.full((height, width), -1, dtype=np.int64)
    if isinstance(source, dict):
        doc, path = source, "<LabelMe dict>"
    else:
        path = Path(source)
        doc = read_labelme(path, log)
        if doc is None:
            return labels, instances
        if dataset_root is not None:
            check_image_path(doc.get("imagePath"), path, Path(dataset_root), log)
    check_image_data(doc.get("imageData"), path, height, width, log)
    for key, want in (("imageHeight", height), ("imageWidth", width)):
        got = doc.get(key)
        if got is not None and got != want:
            log.report(f"{key} is {got!r}, the image is {width}x{height}", path)
    shapes = doc.get("shapes")
    if not isinstance(shapes, list):
        log.report("'shapes' must be a list", path)
        return labels, instances
    groups: list[list] = []  # [label id, group id, outer pts, [hole pts], where]
    for i, s in enumerate(shapes):
        if not isinstance(s, dict):
            log.report(f"shapes[{i}]: must be an object", path)
            continue
        name = s.get("label")
        ws = f"shapes[{i}] (label {name!r})"
        ok = True
        if not isinstance(name, str) or name not in PART_IDS:
            log.report(f"{ws}: unknown label; expected one of {', '.join(PART_IDS)}{_label_hint(name)}", path)
            ok = False
        stype = s.get("shape_type", "polygon")
        if stype not in (None, "polygon"):
            log.report(f"{ws}: shape_type {stype!r} is not supported (only polygon)", path)
            ok = False
        gid = s.get("group_id")
        if gid is not None and (isinstance(gid, bool) or not isinstance(gid, int) or gid < 0):
            log.report(f"{ws}: group_id must be null or an arm index >= 0, got {gid!r}", path)
            ok = False
        elif gid is not None and arms is not None and gid >= len(arms):
            log.report(f"{ws}: group_id {gid} but the procedure's kinematics have {len(arms)} arm(s) "
                       f"({', '.join(arms) or 'none'}; group_id = index in this name order)", path)
            ok = False
        flags = s.get("flags") or {}
        if not isinstance(flags, dict):
            log.report(f"{ws}: flags must be an object", path)
            ok = False
            flags = {}
        pts = _points(s.get("points"), ws, path, log)
        if pts is not None and (far := _far_outside(pts, height, width)):
            log.report(f"{ws}: {far}", path)
            continue
        if not ok or pts is None:
            continue
        lid = PART_IDS[name]
        if flags.get("hole") is True:
            owner = next((g for g in reversed(groups) if g[0] == lid and g[1] == gid), None)
            if owner is None:
                log.report(f"{ws}: hole polygon with no outer {name} polygon (group_id {gid}) before it", path)
                continue
            owner[3].append(pts)
        else:
            groups.append([lid, gid, pts, [], ws])
    for lid, gid, outer, holes, ws in groups:
        x0, y0 = (max(math.floor(v) - 1, 0) for v in outer.min(axis=0))
        x1, y1 = (math.ceil(v) + 2 for v in outer.max(axis=0))
        x1, y1 = min(x1, width), min(y1, height)
        m = np.zeros((max(y1 - y0, 0), max(x1 - x0, 0)), dtype=np.uint8)
        if m.size:
            _fill(m, outer, 1, (x0, y0))
        if not m.any():
            (xa, ya), (xb, yb) = outer.min(axis=0), outer.max(axis=0)
            log.report(f"{ws}: the polygon covers no pixel of the {width}x{height} image (x {xa:.6g} to {xb:.6g}, "
                       f"y {ya:.6g} to {yb:.6g}): entirely outside it?", path)
            continue
        for h in holes:
            _fill(m, h, 0, (x0, y0))
        sel = m.astype(bool)
        labels[y0:y1, x0:x1][sel] = lid
        instances[y0:y1, x0:x1][sel] = -1 if gid is None else gid
    return labels, instances


__all__ = ["label_map_to_labelme", "labelme_to_label_map", "read_labelme",
           "write_labelme"]
