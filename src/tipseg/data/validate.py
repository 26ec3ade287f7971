"""``tipseg validate``: check a whole dataset and collect every problem (file and line / field).

Runs the same readers as training (with a collecting :class:`~tipseg.data.problems.ProblemLog`), plus
what they only check per frame on load, with the loader's own functions (``read_image``,
``labelme_to_label_map``, ``read_mask``, ``KinematicsTable.match``): every image decodes in full as 8-bit
RGB of the camera's size, every LabelMe file parses with known labels, >= 3 points inside the image, an
``imagePath`` inside the dataset and group ids < the number of arms, the optional exact masks are
readable, every frame matches the camera and every arm within the tolerance, and every instrument model
loads (its mesh files exist).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from tipseg.data.format import (
    Dataset,
    Procedure,
    arm_mask_path,
    read_dataset,
    read_image,
    read_mask,
)
from tipseg.data.kinematics import DEFAULT_TOLERANCE_S, KinematicsTable, read_kinematics
from tipseg.data.kinematics_checks import check_kinematics
from tipseg.data.labelme import labelme_to_label_map, read_labelme
from tipseg.data.problems import Problem, ProblemLog
from tipseg.errors import TipsegError
from tipseg.progress import track


@dataclass(frozen=True)
class ProcedureSummary:
    name: str
    frames: int
    labelled: int
    arms: tuple[str, ...]
    instrument_types: tuple[str, ...]
    time_range: tuple[float, float] | None


@dataclass
class ValidationReport:
    root: Path
    problems: list[Problem] = field(default_factory=list)
    dataset: Dataset | None = None
    procedures: list[ProcedureSummary] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary_lines(self) -> list[str]:
        ds = self.dataset
        frames = sum(p.frames for p in self.procedures)
        labelled = sum(p.labelled for p in self.procedures)
        arms = sorted({a for p in self.procedures for a in p.arms})
        types = sorted({t for p in self.procedures for t in p.instrument_types})
        head = (f"dataset {ds.name!r} at {self.root}: {len(self.procedures)} procedures, {frames} frames "
                f"({labelled} labelled), arms: {', '.join(arms) or 'none'}, "
                f"instrument types: {', '.join(types) or 'none'}")
        lines = [head]
        for p in self.procedures:
            span = "" if p.time_range is None else f", kinematics {p.time_range[0]:g}-{p.time_range[1]:g} s"
            lines.append(f"  {p.name}: {p.frames} frames ({p.labelled} labelled), arms {', '.join(p.arms) or 'none'}, "
                         f"instruments {', '.join(p.instrument_types) or 'none'}{span}")
        return lines + [f"note: {n}" for n in self.notes]


def _check_image(path: Path, size: tuple[int, int] | None, what: str, where: str, log: ProblemLog) -> None:
    """The loader's own check (:func:`~tipseg.data.format.read_image`): decoded in full, 8-bit RGB, camera size."""
    try:
        read_image(path, size, what, where)
    except TipsegError as err:
        log.add(err)


def _check_instruments(ds: Dataset, report: ValidationReport, log: ProblemLog) -> dict:
    """The models that load, by instrument type (the kinematics view check uses their geometry)."""
    try:
        from tipseg.instruments import load_instrument
    except ImportError as err:  # the instruments room is optional for validation
        report.notes.append(f"instrument models not checked ({err})")
        return {}
    models = {}
    for itype, spec in ds.instruments.items():
        try:
            models[itype] = load_instrument(spec, ds.root)
        except TipsegError as err:
            log.report(f"instruments.{itype} ({spec}): {err.problem}", err.where or ds.root / "dataset.yaml")
    return models


def _check_procedure(proc: Procedure, tolerance_s: float, log: ProblemLog,
                     builtin_types: frozenset[str] = frozenset(), models: dict | None = None) -> ProcedureSummary:
    # no kinematics.csv: an image-only procedure (valid for image-only methods and scoring)
    n_before = len(log)
    kin: KinematicsTable = read_kinematics(proc.folder / "kinematics.csv", proc.instrument_types, log,
                                           proc.static_camera) \
        if proc.has_kinematics else KinematicsTable(proc.folder / "kinematics.csv")
    attached = proc.__dict__.get("kinematics")
    kin.transform = attached.transform if attached is not None else None  # a calibration: frames match through it
    proc.__dict__["kinematics"] = kin  # what was read, for the summary
    # group ids index the arms only when the kinematics read cleanly (else every label would add a derived line)
    arms = kin.arm_names if proc.has_kinematics and len(log) == n_before else None
    if proc.has_kinematics:
        check_kinematics(kin, proc.camera_left, log, builtin_types, models)
    cam, rcam = proc.camera_left, proc.camera_right or proc.camera_left
    size = None if cam is None else (cam.width, cam.height)
    rsize = None if rcam is None else (rcam.width, rcam.height)
    can_match = kin.camera is not None or kin.static_camera is not None
    labelled = sum(rec.label is not None for rec in proc.frames)

    def check_frame(rec) -> list:
        """Every problem of one frame (its images decoded in full, its labels, masks and matching)."""
        flog = ProblemLog(collect=True)
        where = f"{proc.folder / 'frames.csv'}:{rec.line} (frame {rec.frame_id})"
        _check_image(rec.left, size, "left", where, flog)
        if rec.right is not None:
            _check_image(rec.right, rsize, "right", where, flog)
        if rec.label is not None:
            if not rec.label.is_file():
                flog.report(f"label file {rec.label} does not exist", where)
            elif cam is not None:
                labelme_to_label_map(rec.label, cam.height, cam.width, dataset_root=proc.dataset_root, log=flog,
                                     arms=arms)
            else:  # a broken camera.yaml: the shapes cannot be checked against the image size, the JSON can
                read_labelme(rec.label, flog)
        if rec.mask is not None:
            for path, top in ((rec.mask, 3), (arm_mask_path(rec.mask), None)):
                if path == rec.mask or path.exists():
                    try:
                        read_mask(path, size, max_value=top)
                    except TipsegError as err:
                        flog.add(err)
        if can_match:
            try:
                kin.match(rec.timestamp_s, tolerance_s, where)
            except TipsegError as err:
                flog.add(err)
        return flog.problems

    # decoding is most of the time and OpenCV releases the GIL: frames are checked in threads, reported in order
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for problems in track(pool.map(check_frame, proc.frames), f"validate {proc.name}", total=len(proc.frames)):
            log.problems.extend(problems)
    return ProcedureSummary(proc.name, len(proc.frames), labelled, kin.arm_names, tuple(sorted(kin.instrument_types)),
                            kin.time_range)


def validate_dataset(root: str | Path, tolerance_s: float = DEFAULT_TOLERANCE_S,
                     check_instruments: bool = True, prepare=None) -> ValidationReport:
    """Check everything; the report lists every problem found (empty = valid) and a summary. ``prepare``: called
    with the read dataset before the checks (``validate --calibration`` attaches the calibration there, so the
    calibrated kinematics are checked); a TipsegError it raises is reported as a problem."""
    root = Path(root)
    log = ProblemLog(collect=True)
    report = ValidationReport(root)
    ds = read_dataset(root, log)
    report.dataset = ds
    if prepare is not None and ds.procedures:
        try:
            prepare(ds)
        except TipsegError as err:
            log.report(err.problem, err.where or root)
    models = _check_instruments(ds, report, log) if check_instruments and ds.instruments else {}
    from tipseg.instruments import BUILTIN_MODELS

    builtin = frozenset(t for t, spec in ds.instruments.items()  # types whose part frames follow the dVRK chain
                        if spec.startswith("builtin:") and spec.split(":", 1)[1] in BUILTIN_MODELS)
    for proc in ds.procedures.values():
        if proc.folder.is_dir():
            report.procedures.append(_check_procedure(proc, tolerance_s, log, builtin, models))
    image_only = [p.name for p in ds.procedures.values() if p.folder.is_dir() and not p.has_kinematics]
    if image_only:
        report.notes.append(f"{len(image_only)} procedure(s) without kinematics.csv ({', '.join(image_only)}): "
                            "image-only, for image-only methods and scoring; kinematics methods refuse them")
    # one problem per distinct (where, message), in the order found
    report.problems = list(dict.fromkeys(log.problems))
    return report


__all__ = ["ProcedureSummary", "ValidationReport", "validate_dataset"]
