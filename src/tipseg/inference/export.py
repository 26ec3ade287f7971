"""``tipseg export CKPT --onnx model.onnx``: the network as ONNX, checked against PyTorch.

Inputs ``image`` (1, 3, H, W) float32, ImageNet-normalised and letterboxed as ``Segmenter`` does, and, for
methods that use the kinematics, ``render`` (1, H, W) int64 part labels of R; output ``logits`` (1, 4,
H, W) at the network's input size (H, W of the preset). Rendering, letterboxing and mapping back stay in
Python. The file's metadata records the method, preset, input size and config, so ``--backend onnx`` can
refuse a file of another preset.

The check runs onnxruntime and PyTorch on real inputs (frames of a dataset procedure with their rendered
R, or, without a dataset, random ones) and requires a max abs logit difference < 1e-3.

Export is done on a copy of the network with BatchNorm momentum 0: torch's exporter runs the model while
tracing, which would otherwise move the running statistics of the network it exports.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import torch

from tipseg.atomic import temporary_name
from tipseg.errors import TipsegError
from tipseg.inference.onnx_network import ONNX_FORMAT
from tipseg.inference.segmenter import Segmenter

MAX_LOGIT_DIFF = 1e-3


class _Logits(torch.nn.Module):
    def __init__(self, net: torch.nn.Module, uses_render: bool):
        super().__init__()
        self.net, self.uses_render = net, uses_render

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(image, render if self.uses_render else None).logits


def check_inputs(segmenter, dataset=None, procedure: str | None = None, frames: int = 2) -> list[tuple]:
    """(image, render) network inputs: letterboxed frames of a procedure with their R, or random ones."""
    from tipseg.data.letterbox import Letterbox
    from tipseg.data.torch_dataset import normalise

    hw = segmenter.config.model.input_hw
    if dataset is None:
        g = torch.Generator().manual_seed(0)
        return [(torch.randn(1, 3, *hw, generator=g), torch.randint(0, 4, (1, *hw), generator=g))]
    from tipseg.data import read_dataset
    from tipseg.data.splits import check_procedures

    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    if not ds.procedures:
        raise TipsegError("the dataset has no procedures to check the export on", f"{ds.root}/dataset.yaml")
    proc = ds.procedures[check_procedures(ds, [procedure])[0] if procedure else next(iter(ds.procedures))]
    out = []
    for i in range(min(frames, len(proc.frames))):
        frame = proc.load_frame(i, load_right=False, load_labels=False)
        lb = Letterbox.fit(frame.left.shape[:2], hw)
        render = segmenter.render(frame.kinematics, proc.camera_left).labels if segmenter.uses_kinematics \
            else np.zeros(frame.left.shape[:2], np.uint8)
        out.append((normalise(torch.from_numpy(lb.image(frame.left)).permute(2, 0, 1))[None],
                    torch.from_numpy(lb.labels(render).astype(np.int64))[None]))
    return out


def export_onnx(checkpoint, onnx_path, dataset=None, procedure: str | None = None, opset: int = 17) -> dict:
    import onnx
    import onnxruntime as ort


    onnx_path = Path(onnx_path)
    if onnx_path.is_dir():
        raise TipsegError("is a folder; --onnx needs a file name", onnx_path)
    seg = Segmenter.from_checkpoint(checkpoint, instruments=dataset)
    inputs = check_inputs(seg, dataset, procedure)
    net = copy.deepcopy(seg.net).eval()
    for m in net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.0
    model = _Logits(net, seg.uses_kinematics).eval()
    example = inputs[0] if seg.uses_kinematics else inputs[0][:1]
    names = ["image", "render"] if seg.uses_kinematics else ["image"]
    with torch.no_grad():
        model(*example)  # warm caches (the resampled position embedding) outside the trace
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(onnx_path)  # unique: two exports of one file never share it
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, example, str(tmp), input_names=names, output_names=["logits"], dynamo=False,
                          opset_version=opset)
    proto = onnx.load(str(tmp))
    meta = {"tipseg": ONNX_FORMAT, "method": seg.config.method, "label": seg.config.label, "preset": seg.preset,
            "input_hw": json.dumps(list(seg.config.model.input_hw)), "config": seg.config.model_dump_json()}
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=str(v))
    onnx.save(proto, str(tmp))
    sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    diffs, agree = [], []
    for image, render in inputs:
        feed = {"image": image.numpy()} | ({"render": render.numpy()} if seg.uses_kinematics else {})
        got = sess.run(None, feed)[0]
        with torch.no_grad():
            ref = _Logits(seg.net, seg.uses_kinematics)(image, render).numpy()
        diffs.append(float(np.abs(got - ref).max()))
        agree.append(float((got.argmax(1) == ref.argmax(1)).mean()))
    if max(diffs) >= MAX_LOGIT_DIFF:
        tmp.unlink(missing_ok=True)
        raise TipsegError(f"onnxruntime and PyTorch differ: max abs logit difference {max(diffs):.3g} >= {MAX_LOGIT_DIFF}",
                          onnx_path)
    tmp.replace(onnx_path)
    return {"onnx": str(onnx_path), "method": seg.config.method, "preset": seg.preset,
            "input_hw": list(seg.config.model.input_hw), "inputs": names, "checked_frames": len(inputs),
            "real_inputs": dataset is not None, "max_abs_logit_diff": max(diffs), "label_agreement": min(agree)}
