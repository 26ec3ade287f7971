"""An ONNX export of a tipseg network run with onnxruntime, called like the PyTorch networks.

``tipseg export`` writes the file (:mod:`tipseg.inference.export`); :class:`tipseg.inference.Segmenter`
runs it with ``onnx=`` instead of the checkpoint's PyTorch network.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tipseg.errors import TipsegError
from tipseg.models.vkgl import VKGLOutput

ONNX_FORMAT = "tipseg-onnx-1"


class OnnxNetwork:
    """An exported network with the PyTorch networks' call: ``net(image, render) -> VKGLOutput``."""

    def __init__(self, path, config, preset: str):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise TipsegError("ONNX file not found", path)
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as err:  # noqa: BLE001 - any unreadable file is the user's input problem
            raise TipsegError(f"not a readable ONNX file ({str(err)[:160]})", path) from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("tipseg") != ONNX_FORMAT:
            raise TipsegError("not a tipseg ONNX export (no tipseg metadata)", path)
        if meta.get("config") != config.model_dump_json():
            raise TipsegError(f"exported from another network (method {meta.get('method')}, preset {meta.get('preset')}, "
                              f"input {meta.get('input_hw')}) than the checkpoint ({config.method}, {preset}, "
                              f"input {list(config.model.input_hw)})", path)
        self.inputs = [i.name for i in self.session.get_inputs()]

    def eval(self):
        return self

    def to(self, device):
        return self

    def __call__(self, image: torch.Tensor, render: torch.Tensor | None = None):
        feed = {"image": image.cpu().numpy().astype(np.float32)}
        if "render" in self.inputs:
            feed["render"] = render.cpu().numpy().astype(np.int64)
        return VKGLOutput(torch.from_numpy(self.session.run(None, feed)[0]))
