# A rig that differs more than bench/rig_new_lab.yaml the other way (issue #32): the rod 25 % shorter than
# the packaged 0.5 m (0.375 m), the camera 15 % lower (0.61 m), turned -6 deg, tilted 3 deg (-2.1 deg,
# 2.1 deg), barrel distortion k1 -0.12, the webcam preset. Its from-sim model: `rodservo train --from-sim
# --config` this file.

loop:
  rate_hz: 30.0              # fixed loop rate
  max_seconds: 120.0         # time limit of a run (exit code 3)

robot:
  driver: sim                # sim | fake | ur5
  arms:
    - name: left
      host: 192.168.1.101
      base_pose: [-0.55, 0.0, 0.0]            # arm base in the table frame (sim and distance limit only)
      start_pose: [0.4, 0.0, 0.0]
      workspace_min: [0.34, -0.06, -0.35]
      workspace_max: [0.46, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]           # |vx|, |vy| [m/s], |wz| [rad/s] (paper V-D)
    - name: right
      host: 192.168.1.102
      base_pose: [0.55, 0.0, 3.141592653589793]
      start_pose: [0.4, 0.0, 0.0]
      workspace_min: [0.34, -0.06, -0.35]
      workspace_max: [0.46, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]
  gripper_distance: [0.19, 0.35]              # [m]; below the rod length, so it is never over-stretched

rod:
  length: 0.375
  segments: 100
  mode: dual                 # dual: both ends held; single: one end fixed (the paper's simulation)

camera:
  driver: sim
  width: 640
  height: 480
  max_frame_age_s: 0.2
  sim:
    preset: webcam           # all of the C270's flaws (lens, light, shadows, grippers, noise, MJPG, latency)
    height: 0.61
    yaw: -0.1047
    center: [0.0, 0.05]
    tilt: [-0.037, 0.037]
    distortion: [-0.12, 0.02]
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
