# Cadaver total mesorectal excision: yellow, glistening mesorectal fat and white areolar planes
# dominate; diathermy dissection makes smoke common; the camera often works close.
name: cadaver_tme
description: Cadaver total mesorectal excision (yellow mesorectal fat, smoke, close work)
tissue:
  base_rgb: [0.80, 0.58, 0.45]
  shadow_rgb: [0.40, 0.22, 0.12]
  colour_variation: 0.10
  organ_rgb: [0.72, 0.45, 0.42]
  organ_fraction: 0.20
  fat_rgb: [0.92, 0.74, 0.40]
  fat_fraction: 0.55
  vessel_rgb: [0.48, 0.18, 0.16]
  vessel_density: 0.5
  blood_rgb: [0.35, 0.07, 0.05]
  blood_fraction: 0.04
  gloss: 0.8
  shininess: 90
  wetness: 0.6
  fold_count: 8
  fold_height_mm: 5.0
  organ_count: 3
  organ_height_mm: 25
  roughness_mm: 0.4  # version 4: halved (smooth membranes, not bumps everywhere)
lighting:
  exposure: 1.0
  white_balance: [1.0, 1.0, 0.95]
  vignetting: 0.40
  ambient: 0.06
  noise_std: 0.014
  jpeg_quality: 85
  sharpening: 0.45
scene:
  working_distance_mm: {low: 46, high: 70}
  camera_tilt_deg: {low: 15, high: 40}
  instrument_mix: {curved_scissors: 0.4, maryland_bipolar_forceps: 0.3, cadiere_forceps: 0.3}
  third_arm_probability: 0.25
  # a 0-degree scope with a wide field along the mesorectal planes; few clips, a swab now and then
  fov_deg: 80
  scope_angle_deg: 0
artefacts:
  occlusion: 0.15
  close_focus: 0.10
  smoke: 0.30
  non_robotic: 0.06
  blood_on_instruments: 0.10
  reflections: 0.10
  motion_blur: 0.10
# what the procedure leaves on the tissue (unlabelled): synth/distractors.py
distractors:
  suture_strands: 0.1
  needle_probability: 0.0
  gauze_probability: 0.3
  clips: 0.3
  polymer_clip_share: 0.3
