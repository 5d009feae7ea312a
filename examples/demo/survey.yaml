# synthetic survey: lampflow synth demo --seed 0 --frames 150
name: synth-demo
frames:
  video: frames.mp4
  fps: 30.0
  stride: 1
  t0: 0.0
camera:
  intrinsics: camera.yaml
  extrinsic:
  - -0.05
  - 0.03
  - -0.12
  - -0.488187943
  - 0.494189017
  - -0.498339022
  - 0.518756173
poses: poses.tum
catalogue: ../../catalogue/lamps.yaml
building: building.xml
ground_truth: ground_truth/
