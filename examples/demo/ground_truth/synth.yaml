scene: demo
seed: 0
frames: 150
fps: 30.0
image_size:
- 640
- 480
pose_noise:
  rate_hz: 2.0
  white_translation_m: 0.006
  white_rotation_deg: 0.12
  drift_translation_m_per_sqrt_s: 0.003
  drift_yaw_deg_per_sqrt_s: 0.03
extrinsic_T_D_C:
- -0.05
- 0.03
- -0.12
- -0.488187943
- 0.494189017
- -0.498339022
- 0.518756173
exposure_s: 0.016666666666666666
triangles: 4832
lamps:
  L001:
    state: healthy
    intensity: 0.9893
    scale:
    - 1.00109
    - 1.0021
    - 0.97857
  L002:
    state: healthy
    intensity: 0.8732
    scale:
    - 0.99858
    - 1.01104
    - 1.00384
  L003:
    state: healthy
    intensity: 0.8782
    scale:
    - 0.99933
    - 1.025
    - 1.01028
  L004:
    state: healthy
    intensity: 0.9356
    scale:
    - 1.0042
    - 0.98892
    - 0.99175
  L005:
    state: healthy
    intensity: 0.8954
    scale:
    - 0.99618
    - 1.01313
    - 0.96314
  L006:
    state: healthy
    intensity: 0.9623
    scale:
    - 0.99986
    - 1.01293
    - 1.00839
  L007:
    state: healthy
    intensity: 0.9179
    scale:
    - 1.00134
    - 1.01304
    - 0.98791
  L008:
    state: healthy
    intensity: 0.9823
    scale:
    - 0.99974
    - 1.00127
    - 1.03382
auto_exposure_gain:
  min: 0.7727
  max: 0.8943
