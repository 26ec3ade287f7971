"""Network-only fps (batch 1, inference_mode) of the cpu preset and smaller candidates for a realtime preset.
Run on a quiet machine: .venv/bin/python benchmarks/network_sizes.py (docs/performance.md, "Live pipeline")."""
import json
import time

import torch

from tipseg.config import MODEL_PRESETS, ModelConfig
from tipseg.models import build_network

base = MODEL_PRESETS["cpu"].model_dump()
cands = {
 "cpu": {},
 "96x128": {"input_size": 128, "input_height": 96},
 "160x128-thin": {"transformer_layers": 1, "decoder_channels": (64, 32, 16, 16, 8)},
 "96x128-thin": {"input_size": 128, "input_height": 96, "transformer_layers": 1, "decoder_channels": (64, 32, 16, 16, 8)},
 "112x144": {"input_size": 144, "input_height": 112},
}
for name, upd in cands.items():
    cfg = ModelConfig.model_validate(base | upd)
    torch.manual_seed(0); net = build_network("vkgl", cfg).eval()
    x = torch.randn(1, 3, *cfg.input_hw); r = torch.randint(0, 4, (1, *cfg.input_hw))
    with torch.inference_mode():
        for _ in range(5): net(x, r)
        n=40; t0=time.perf_counter()
        for _ in range(n): net(x, r)
    fps = n/(time.perf_counter()-t0)
    print(json.dumps({"name": name, "hw": cfg.input_hw, "fps": round(fps,1), "params_m": round(sum(p.numel() for p in net.parameters())/1e6,2)}), flush=True)
