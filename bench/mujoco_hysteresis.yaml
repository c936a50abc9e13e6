# There and back on the soft cable (friction μ 0.8 outweighs bending ≈ 12×): three shapes, then back through
# them (A → B → C → B → A), each recorded through the rig first (from the start pose and back), then servoed in
# turn, each with its own convergence. `rodservo run --config bench/mujoco_hysteresis.yaml --sim-time
# --set features.model=M.pt` with the model the first day gives the cable (collect + train, or --from-sim).
robot:
  driver: mujoco
  mujoco:
    preset: soft_cable
    friction: 0.8
camera:
  driver: sim
  sim:
    preset: webcam
target:
  mode: sequence
  sequence:
    - pose: [0.36, 0.02, 0.1, 0.34, -0.01, -0.05]
    - pose: [0.38, -0.02, -0.1, 0.36, 0.02, 0.1]
    - pose: [0.33, 0.03, 0.2, 0.33, 0.0, -0.15]
    - pose: [0.38, -0.02, -0.1, 0.36, 0.02, 0.1]
    - pose: [0.36, 0.02, 0.1, 0.34, -0.01, -0.05]
loop:
  max_seconds: 240.0
