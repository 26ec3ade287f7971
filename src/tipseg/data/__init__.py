"""The on-disk dataset (docs/data-format.md): reading, writing, LabelMe I/O, kinematics matching, validation."""

from tipseg.data.format import (
    CAMERA_YAML,
    DATASET_YAML,
    FRAMES_CSV,
    KINEMATICS_CSV,
    Dataset,
    Frame,
    FrameRecord,
    Procedure,
    read_dataset,
    read_image,
    read_procedure,
    require_kinematics,
)
from tipseg.data.kinematics import (
    CAMERA_ARM,
    CAMERA_INSTRUMENT,
    CAMERA_PART,
    DEFAULT_TOLERANCE_S,
    KINEMATICS_COLUMNS,
    ArmKinematics,
    FrameKinematics,
    KinematicsRow,
    KinematicsTable,
    read_kinematics,
    write_kinematics,
)
from tipseg.data.labelme import (
    label_map_to_labelme,
    labelme_to_label_map,
    read_labelme,
    write_labelme,
)
from tipseg.data.problems import Problem, ProblemLog
from tipseg.data.validate import ProcedureSummary, ValidationReport, validate_dataset
from tipseg.data.writer import DatasetWriter, ProcedureWriter
from tipseg.overlap import iou  # re-exported: tipseg.data.iou is public (bench/render.py imports it)

__all__ = [
    "CAMERA_ARM", "CAMERA_INSTRUMENT", "CAMERA_PART", "CAMERA_YAML", "DATASET_YAML", "DEFAULT_TOLERANCE_S",
    "FRAMES_CSV", "KINEMATICS_COLUMNS", "KINEMATICS_CSV", "ArmKinematics",
    "Dataset", "DatasetWriter", "Frame", "FrameKinematics", "FrameRecord", "KinematicsRow", "KinematicsTable",
    "Problem", "ProblemLog", "Procedure", "ProcedureSummary", "ProcedureWriter", "ValidationReport", "iou",
    "label_map_to_labelme", "labelme_to_label_map", "read_dataset", "read_image", "read_kinematics",
    "read_labelme", "read_procedure", "require_kinematics", "validate_dataset", "write_kinematics", "write_labelme",
]
