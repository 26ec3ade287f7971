"""Fast-vs-full fidelity of quadric decimation on real CAD meshes (issue 9, docs/instruments.md).

    .venv/bin/python benchmarks/decimation_real_cad.py MESH_DIR [--out docs/results/decimation_real_cad.json]

For each mesh file: triangles, the worst-view silhouette IoU (six orthographic views, 160 px,
``tipseg.instruments.model.decimation_fidelity``) of decimation rates 10, 5, 3 and 2 against the full
mesh, read as tipseg reads CAD (duplicated STL vertices merged), and the rate tipseg then uses (the
largest of 10, 5, 2.5, 1.25 -> 1 keeping DECIMATION_TOLERANCE).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from tipseg.instruments.model import DECIMATION_TOLERANCE, InstrumentModel, MeshPiece, decimation_fidelity

p = argparse.ArgumentParser()
p.add_argument("folder")
p.add_argument("--out")
args = p.parse_args()
rows = {}
for f in sorted(Path(args.folder).glob("*.[sS][tT][lL]")):
    raw = o3d.io.read_triangle_mesh(str(f))
    merged = o3d.io.read_triangle_mesh(str(f)).remove_duplicated_vertices()
    ext = np.asarray(merged.get_axis_aligned_bounding_box().get_extent())
    row = {"triangles": len(merged.triangles), "vertices_in_file": len(raw.vertices), "vertices_merged": len(merged.vertices),
           "watertight": bool(merged.is_watertight()), "extent_m": [round(float(e), 4) for e in ext]}
    for rate in (10, 5, 3, 2):
        row[f"iou_rate{rate}"] = round(decimation_fidelity(merged, rate), 4)
        row[f"iou_rate{rate}_unmerged"] = round(decimation_fidelity(raw, rate), 4)
    model = InstrumentModel(f.stem, [MeshPiece("base", merged), MeshPiece("wrist", merged), MeshPiece("tip", merged)],
                            check_decimation=True)
    model.piece_arrays(10.0)
    row["rate_used_for_10"] = float(model.decimation_notes[0].rsplit("using ", 1)[1]) if model.decimation_notes else 10.0
    rows[f.name] = row
    print(f.name, json.dumps(row), flush=True)
result = {"benchmark": "decimation_real_cad", "tolerance": DECIMATION_TOLERANCE, "meshes": rows,
          "command": " ".join(sys.argv)}
if args.out:
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
