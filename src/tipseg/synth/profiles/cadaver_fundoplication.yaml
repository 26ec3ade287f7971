# Cadaver fundoplication: upper abdomen under the liver: a dark red-brown liver lobe fills part of the
# view, the stomach fundus is pale, the light is slightly cold, the field is deeper.
name: cadaver_fundoplication
description: Cadaver fundoplication (liver lobe, pale fundus, cold light, deeper field)
tissue:
  base_rgb: [0.76, 0.50, 0.50]
  shadow_rgb: [0.35, 0.15, 0.15]
  colour_variation: 0.10
  organ_rgb: [0.45, 0.20, 0.18]
  organ_fraction: 0.45
  fat_rgb: [0.86, 0.72, 0.46]
  fat_fraction: 0.15
  vessel_rgb: [0.42, 0.16, 0.20]
  vessel_density: 0.6
  blood_rgb: [0.32, 0.07, 0.07]
  blood_fraction: 0.03
  gloss: 0.6
  shininess: 110
  wetness: 0.55
  fold_count: 6
  fold_height_mm: 4.0
  organ_count: 2
  organ_height_mm: 30
  roughness_mm: 0.2  # version 4: halved (smooth membranes, not bumps everywhere)
lighting:
  exposure: 1.1
  white_balance: [0.92, 1.0, 1.08]
  vignetting: 0.35
  ambient: 0.07
  noise_std: 0.012
  jpeg_quality: 85
  sharpening: 0.35
scene:
  working_distance_mm: {low: 54, high: 85}
  camera_tilt_deg: {low: 25, high: 50}
  instrument_mix: {large_needle_driver: 0.5, cadiere_forceps: 0.3, maryland_bipolar_forceps: 0.2}
  third_arm_probability: 0.3
  # a 30-degree scope looking down at the hiatus under the liver; the wrap is sutured: threads and a needle, no clips
  fov_deg: 70
  scope_angle_deg: 30
artefacts:
  occlusion: 0.10
  close_focus: 0.04
  smoke: 0.06
  non_robotic: 0.12
  blood_on_instruments: 0.05
  reflections: 0.12
  motion_blur: 0.06
# what the procedure leaves on the tissue (unlabelled): synth/distractors.py
distractors:
  suture_strands: 1.5
  needle_probability: 0.4
  gauze_probability: 0.2
  clips: 0.0
  polymer_clip_share: 0.0
