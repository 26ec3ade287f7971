# Cadaver distal gastrectomy: unperfused tissue is paler, greyer and browner than live tissue, drier
# (fewer, broader speculars), vessels are dark and sparse, human omentum brings yellow fat.
name: cadaver_distal_gastrectomy
description: Cadaver distal gastrectomy (pale pink-beige, drier, omental fat)
tissue:
  base_rgb: [0.78, 0.55, 0.50]
  shadow_rgb: [0.42, 0.25, 0.20]
  colour_variation: 0.08
  organ_rgb: [0.70, 0.48, 0.45]
  organ_fraction: 0.25
  fat_rgb: [0.88, 0.74, 0.44]
  fat_fraction: 0.30
  vessel_rgb: [0.45, 0.20, 0.22]
  vessel_density: 0.45
  blood_rgb: [0.30, 0.08, 0.07]
  blood_fraction: 0.02
  gloss: 0.45
  shininess: 70
  wetness: 0.45
  fold_count: 10
  fold_height_mm: 4.0
  organ_count: 3
  organ_height_mm: 20
  roughness_mm: 0.25  # version 4: halved (smooth membranes, not bumps everywhere)
lighting:
  exposure: 0.85
  white_balance: [1.0, 1.0, 0.95]
  vignetting: 0.28
  ambient: 0.10
  noise_std: 0.010
  jpeg_quality: 90
  sharpening: 0.45
scene:
  working_distance_mm: {low: 50, high: 78}
  camera_tilt_deg: {low: 15, high: 40}
  instrument_mix: {large_needle_driver: 0.35, maryland_bipolar_forceps: 0.35, curved_scissors: 0.3}
  third_arm_probability: 0.2
  # a 30-degree scope over the stomach, wider field; vessel ligation (gastric and gastroepiploic) leaves clips, titanium and polymer
  fov_deg: 75
  scope_angle_deg: 30
artefacts:
  occlusion: 0.12
  close_focus: 0.05
  smoke: 0.12
  non_robotic: 0.10
  blood_on_instruments: 0.05
  reflections: 0.10
  motion_blur: 0.06
# what the procedure leaves on the tissue (unlabelled): synth/distractors.py
distractors:
  suture_strands: 0.2
  needle_probability: 0.05
  gauze_probability: 0.4
  clips: 1.2
  polymer_clip_share: 0.5
