# A rig that differs from what a model made elsewhere assumed (bench/from_sim.md; README, "No collection").
# The packaged dry run (sim.yaml) with the camera lower, turned, moved and tilted, and a stronger lens
# distortion than the packaged models' camera, seen through the webcam preset. Nobody tuned for these values.

loop:
  rate_hz: 30.0              # fixed loop rate
  max_seconds: 120.0         # time limit of a run (exit code 3)

robot:
  driver: sim                # sim | fake | ur5
  arms:
    - name: left
      host: 192.0.2.101
      base_pose: [-0.55, 0.0, 0.0]            # arm base in the table frame (sim and distance limit only)
      start_pose: [0.35, 0.0, 0.0]
      workspace_min: [0.29, -0.06, -0.35]
      workspace_max: [0.41, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]           # |vx|, |vy| [m/s], |wz| [rad/s] (paper V-D)
    - name: right
      host: 192.0.2.102
      base_pose: [0.55, 0.0, 3.141592653589793]
      start_pose: [0.35, 0.0, 0.0]
      workspace_min: [0.29, -0.06, -0.35]
      workspace_max: [0.41, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]
  gripper_distance: [0.25, 0.47]              # [m]; below the rod length, so it is never over-stretched

rod:
  length: 0.505              # the rod is 5 mm longer than the 0.5 m a model made elsewhere was told (a tape measure's error)
  segments: 100
  mode: dual                 # dual: both ends held; single: one end fixed (the paper's simulation)

camera:
  driver: sim
  width: 640
  height: 480
  max_frame_age_s: 0.2
  sim:
    preset: webcam           # all of the C270's flaws (lens, light, shadows, grippers, noise, MJPG, latency)
    height: 0.70             # 1.5 cm lower than the packaged camera: 1021 px/m instead of 1000 (focal 715 px)
    yaw: 0.035               # turned 2°
    center: [0.012, 0.04]    # moved 1.2 cm along x, 1 cm along y
    tilt: [0.03, -0.02]      # 1.7°, -1.1° off the vertical (the preset's: 1.5°, -1°)
    distortion: [-0.07, 0.025]  # more barrel than the preset's -0.05, 0.02
perception:
  source: image              # image (rendered frame -> mask -> SOM) | truth (the simulator's, for ablations)
  n_points: 50

features:
  kind: dae                  # dae (the paper's deep autoencoder, packaged model) | pca (baseline)
  p: 6                       # >= the 6 command axes; the paper's p = 4 leaves 2 pose directions unseen

estimator:
  kind: r1                   # r1 | sr1 | dfp | bfgs (r1 tracks J best on the circle, see README)

mpc:
  horizon: 10
  alpha: 0.9
  rho: 0.3
  q: [0.05]
  coefficients: exact

convergence:
  t3_px: 1.5
  hold_s: 0.5

target:
  mode: random               # random reachable pose | pose | file
  seed: 1
