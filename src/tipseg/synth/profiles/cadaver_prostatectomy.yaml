# Cadaver prostatectomy: deep, narrow pelvis: darker, stronger vignetting and fall-off, red-brown
# tissue, the camera works close; more occlusion and close focus, some old blood.
name: cadaver_prostatectomy
description: Cadaver prostatectomy (deep dark pelvis, strong vignetting, close work)
tissue:
  base_rgb: [0.70, 0.40, 0.38]
  shadow_rgb: [0.30, 0.10, 0.08]
  colour_variation: 0.12
  organ_rgb: [0.66, 0.42, 0.40]
  organ_fraction: 0.35
  fat_rgb: [0.84, 0.68, 0.42]
  fat_fraction: 0.12
  vessel_rgb: [0.40, 0.12, 0.12]
  vessel_density: 0.7
  blood_rgb: [0.30, 0.05, 0.04]
  blood_fraction: 0.08
  gloss: 0.7
  shininess: 120
  wetness: 0.6
  fold_count: 12
  fold_height_mm: 6.0
  organ_count: 4
  organ_height_mm: 28
  roughness_mm: 0.35  # version 4: halved (smooth membranes, not bumps everywhere)
lighting:
  exposure: 0.85
  white_balance: [1.05, 1.0, 0.92]
  vignetting: 0.50
  ambient: 0.04
  noise_std: 0.018
  jpeg_quality: 82
  sharpening: 0.15
scene:
  working_distance_mm: {low: 44, high: 66}
  camera_tilt_deg: {low: 10, high: 35}
  instrument_mix: {large_needle_driver: 0.3, maryland_bipolar_forceps: 0.4, curved_scissors: 0.3}
  third_arm_probability: 0.3
  # a 30-degree scope down into the narrow pelvis, narrower field; polymer clips on the pedicles, the anastomosis suture and its needle
  fov_deg: 65
  scope_angle_deg: 30
artefacts:
  occlusion: 0.25
  close_focus: 0.12
  smoke: 0.10
  non_robotic: 0.05
  blood_on_instruments: 0.20
  reflections: 0.10
  motion_blur: 0.08
# what the procedure leaves on the tissue (unlabelled): synth/distractors.py
distractors:
  suture_strands: 1.2
  needle_probability: 0.5
  gauze_probability: 0.1
  clips: 1.0
  polymer_clip_share: 0.9
