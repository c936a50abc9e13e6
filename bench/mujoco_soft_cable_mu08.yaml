# The soft cable on MuJoCo (`rodservo ... --config bench/mujoco_soft_cable_mu08.yaml`): the simulated arms hold a
# 6 mm electric cable (robot.mujoco.preset soft_cable: E 50 MPa) on a table with friction μ 0.8, so
# friction outweighs bending (μmg/(EI/L²) ≈ 12); the simulated webcam (the dry run's default camera).
# (μ 0.5: mujoco_soft_cable.yaml.) Needs the mujoco extra: pip install -e '.[mujoco]'.
robot:
  driver: mujoco
  mujoco:
    preset: soft_cable
    friction: 0.8
camera:
  driver: sim
  sim:
    preset: webcam
