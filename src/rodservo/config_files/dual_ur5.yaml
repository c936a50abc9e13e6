# rodservo — the lab: two UR5 arms over RTDE holding an elastic rod, a USB webcam above it.
#   rodservo check --config dual_ur5.yaml              # pre-flight, moves nothing
#   rodservo run   --config dual_ur5.yaml --driver sim  # dry run: same limits and controller, simulated arms + camera
#   rodservo run   --config dual_ur5.yaml              # the real arms
# (a bare name is this file in the current folder, else the packaged copy; `rodservo init` writes one here)
# Relative paths in this file (features.model, target.file, ...) are relative to this file's folder.
# Units: metres, radians, seconds, pixels. Gripper poses (x, y, theta) are in each arm's base frame
# (what the teach pendant shows; theta = rotation of the 6th joint about the base z axis).

loop:
  rate_hz: 30.0
  max_seconds: 180.0
  hold_timeout_s: 2.0        # a hold (no fresh frame, bad centerline) longer than this stops the arms

robot:
  driver: ur5
  arms:
    - name: left
      host: 192.0.2.101   # a placeholder, never dialled: your left controller's IP
      base_pose: [-0.55, 0.0, 0.0]            # measure roughly: used only by the gripper-distance limit and the sim
      start_pose: [0.35, 0.0, 0.0]            # where the arm holds the rod at the start (target home)
      workspace_min: [0.29, -0.06, -0.35]
      workspace_max: [0.41, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]           # the experiment's saturation: 0.01 m/s, 0.01 m/s, 0.1 rad/s
      acceleration: [0.1, 1.0]
    - name: right
      host: 192.0.2.102   # a placeholder, never dialled: your right controller's IP
      base_pose: [0.55, 0.0, 3.141592653589793]
      start_pose: [0.35, 0.0, 0.0]
      workspace_min: [0.29, -0.06, -0.35]
      workspace_max: [0.41, 0.06, 0.35]
      saturation: [0.01, 0.01, 0.1]
      acceleration: [0.1, 1.0]
  gripper_distance: [0.25, 0.47]              # rod length 0.5 m: never stretch it, never crush it
  stop_timeout_s: 0.5
  ur5:
    rtde_frequency: 125.0                     # 125 Hz CB3, 500 Hz e-Series
    speedl_time: 0.1                          # each speedL lasts 0.1 s unless renewed
    acceleration: 0.25
    call_timeout_s: 0.1

rod:                                          # used by the dry run (--driver sim) only
  length: 0.5
  segments: 100
  mode: dual

camera:
  driver: opencv                              # --driver sim switches to the simulated camera
  device: "0"                                 # /dev/video0 (Logitech C270)
  width: 640
  height: 480
  fps: 30.0
  max_frame_age_s: 0.2       # a USB webcam delivers frames 60-100 ms after their exposure (the dry run simulates it)

perception:
  source: image
  n_points: 50

features:
  kind: pca                                   # without a model: PCA fitted at start-up (simulated camera only)
  p: 6
  model: null                                 # the model `rodservo train` writes; its own kind and p then apply

estimator:
  kind: r1                                    # r1 tracks the Jacobian best (rodservo experiment jacobian); bfgs = the paper

mpc:
  horizon: 10
  alpha: 0.9
  rho: 0.3
  q: [0.05]

convergence:
  t3_px: 1.5
  hold_s: 0.5

target:
  mode: pose                                  # the paper's procedure: move here, record the shape, move back, servo
  pose: [0.37, 0.03, 0.2, 0.33, -0.02, -0.15]
  record_speed: 0.5

# Safety caps (rodservo/config/caps.py, docs/config_reference.md): the values above are refused beyond
# these. Raise one only where the lab truly needs more; each has a ceiling it cannot pass, and a raised
# cap is listed in the run log header and the status display.
# caps:
#   linear_speed: 0.05          # m/s, saturation vx, vy (ceiling 0.25)
#   angular_speed: 0.5          # rad/s, saturation wz (ceiling 1.0)
#   linear_acceleration: 0.5    # m/s^2, acceleration[0] and robot.ur5.acceleration (ceiling 2.0)
#   angular_acceleration: 2.0   # rad/s^2, acceleration[1] (ceiling 5.0)
#   hold_timeout_s: 5.0         # loop.hold_timeout_s (ceiling 30)
#   frame_age_s: 0.3            # camera.max_frame_age_s (ceiling 1.0)
#   run_time_s: 1800.0          # loop.max_seconds, run --max-seconds (ceiling 28800)
