"""Which kinematics error terms leave the calibration's residual (issue 21; docs/correction.md).

Generates the development seed's two procedures with the generator's time-varying terms switched off one
at a time (the deviation is drawn at unit size and scaled afterwards, so every variant has the same images,
hand-eye and joint offsets; only the switched-off term differs), then runs ``tipseg bench calibrate`` on each.

    OMP_NUM_THREADS=1 python benchmarks/calibrate_error_terms.py /tmp/calab   # about 10 min on 2 cores

Writes OUT/<variant>/ (datasets) and OUT/<variant>.json (the bench's JSON). The committed figures were made
before the latency term existed; ``latency_ms: 0`` reproduces them (``--latency`` runs with the default search).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config, preset
from tipseg.synth.generator import generate

PROCEDURES = ["cadaver_fundoplication", "porcine_distal_gastrectomy"]
VARIANTS = {
    "default": {},
    "no-clock": {"latency_s": (0.0, 0.0), "jitter_s": 0.0},
    "no-drift": {"drift_rotation_deg": 0.0, "drift_translation_mm": 0.0},
    "no-clock-no-drift": {"latency_s": (0.0, 0.0), "jitter_s": 0.0, "drift_rotation_deg": 0.0,
                          "drift_translation_mm": 0.0},
}


def main(out: str, latency: bool = False) -> None:
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    (root / "calibration.yaml").write_text("{}\n" if latency else "latency_ms: 0\n")
    for name, changes in VARIANTS.items():
        base = preset(SYNTH_PRESETS, "small", "synth preset").model_dump()
        base.update(procedures=PROCEDURES, seed=1, workers=1)
        base["deviation"] = {**base["deviation"], **changes}
        generate(root / name, load_config(SynthConfig, base, name))
        cmd = ["tipseg", "bench", "calibrate", str(root / name), "--frames", "20", "--calibrate-on", "20",
               "--json", "--out", str(root / f"{name}.json"), "--config", str(root / "calibration.yaml")]
        for p in PROCEDURES:
            cmd += ["-p", p]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


if __name__ == "__main__":
    main(sys.argv[1], "--latency" in sys.argv[2:])
