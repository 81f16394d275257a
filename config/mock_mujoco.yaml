# The mock cell with the MuJoCo strip as the true strip (drivers/sim/mujoco_strip.py) instead of
# our rod: the same arm, camera, perception and model errors, judged by the second engine.
base: mock.yaml
name: mock_mujoco
sim:
  engine: mujoco
