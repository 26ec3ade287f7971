# Live porcine distal gastrectomy: perfused, saturated pink-red tissue, very wet and glossy, a dense
# net of vessels, gastric folds, little fat (pigs are lean). The EndoVis-like reference look.
name: porcine_distal_gastrectomy
description: Live porcine distal gastrectomy (perfused, wet, vivid pink-red, lean)
tissue:
  base_rgb: [0.74, 0.48, 0.55]
  shadow_rgb: [0.50, 0.22, 0.26]
  colour_variation: 0.10
  organ_rgb: [0.72, 0.30, 0.33]
  organ_fraction: 0.25
  fat_rgb: [0.86, 0.70, 0.44]
  fat_fraction: 0.06
  vessel_rgb: [0.55, 0.08, 0.12]
  vessel_density: 1.0
  blood_rgb: [0.50, 0.04, 0.05]
  blood_fraction: 0.02
  gloss: 0.85
  shininess: 260
  wetness: 0.6
  fold_count: 14
  fold_height_mm: 5.0
  organ_count: 3
  organ_height_mm: 22
  roughness_mm: 0.3  # version 4: halved (smooth membranes, not bumps everywhere)
lighting:
  exposure: 0.9
  white_balance: [1.0, 1.0, 1.0]
  vignetting: 0.12
  ambient: 0.22
  noise_std: 0.012
  jpeg_quality: 88
  sharpening: 0.55
scene:
  working_distance_mm: {low: 48, high: 74}
  camera_tilt_deg: {low: 15, high: 40}
  instrument_mix: {large_needle_driver: 0.4, maryland_bipolar_forceps: 0.3, cadiere_forceps: 0.3}
  third_arm_probability: 0.2
  # live-animal lab: a 0-degree scope, neutral LED light; the lab ligates with titanium clips and swabs with gauze
  scope_angle_deg: 0
artefacts:
  occlusion: 0.15
  close_focus: 0.05
  smoke: 0.10
  non_robotic: 0.08
  blood_on_instruments: 0.15
  reflections: 0.15
  motion_blur: 0.08
# what the procedure leaves on the tissue (unlabelled): synth/distractors.py
distractors:
  suture_strands: 0.3
  needle_probability: 0.1
  gauze_probability: 0.3
  clips: 0.8
  polymer_clip_share: 0.0
