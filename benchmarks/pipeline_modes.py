"""Segmenter.stream on a trained checkpoint: pipelined (worker thread) against one frame after the other, and with
Open3D, OpenCV or torch limited to one thread. Run on a quiet machine with a trained cpu-preset checkpoint:
  .venv/bin/python benchmarks/pipeline_modes.py CKPT DATASET PROCEDURE   (docs/performance.md, "Live pipeline")."""
import sys
import time

import cv2
import numpy as np
import torch

from tipseg.bench.streams import procedure_stream
from tipseg.inference.segmenter import Segmenter

ck, dataset, procedure = sys.argv[1:4]
camera, instruments, frames, log = procedure_stream(dataset, procedure, 1280, 960, 40)
seg = Segmenter.from_checkpoint(ck, instruments=instruments)
def run(label, **kw):
    it = seg.stream(frames, log, camera, **kw); next(it)
    t0=time.perf_counter(); out=[r.prediction.timings_ms for r in it]; wall=time.perf_counter()-t0
    med={k: round(float(np.median([t[k] for t in out])),1) for k in out[0]}
    print(label, "fps", round(len(out)/wall,2), med, flush=True)
run("pipelined")
run("serial", pipelined=False)

from tipseg.render import KinematicsRenderer

seg._renderer = KinematicsRenderer(seg.config.render, threads=1)
run("pipelined o3d1")
run("serial o3d1", pipelined=False)
cv2.setNumThreads(1)
run("pipelined o3d1 cv1")
run("serial o3d1 cv1", pipelined=False)
cv2.setNumThreads(-1)
seg._renderer = KinematicsRenderer(seg.config.render)
torch.set_num_threads(1)
run("pipelined torch1")
run("serial torch1", pipelined=False)
