# The lab cell on mocks: the same geometry, limits and perception, with the mock
# UR5e, the mock gripper and the mock camera rendering the simulated strip.
# `sim.model_error` makes the true strip differ from the planner's model the way
# real food does (stiffer, heavier than the gravity-free elastica, grasped
# off-centre); config/demo.yaml adds a grasp that gives way during the transport.
base: cell.yaml
name: mock
robot: {type: mock, noise: 0.0}
gripper: {type: mock}
camera: {type: mock, width: 640, height: 480, fps: 15}
calibration: {camera: null, tray: null}   # the mock camera's and tray's true models are known
sim:
  seed: 0
  model_error:               # drivers/sim/model_error.py: the true strip vs the planner's model
    stiffness_scale: 1.6     # EI_true = EI * scale
    length_scale: 1.0        # L_true = L * scale
    gravity_scale: 1.0       # the planner's elastica has no gravity; the simulated strip has 9.81 m/s^2
    grasp_offset: 0.0        # m, more of the strip held (+) than planned
    friction_scale: 1.0      # mu_true = mu * scale
  bounds:                    # bench/campaign.py draws model errors uniformly in these ranges
    stiffness_scale: [0.7, 1.6]
    length_scale: [0.98, 1.02]
    gravity_scale: 1.0
    grasp_offset: [-0.003, 0.003]
    friction_scale: [0.9, 1.2]
    # the natural curl, both signs (cell/curl.py measures it at LOAD and turns the wrist where it
    # opposes the plan's bow), and a small stress-free bow that decides a strip too straight to tell
    rest_curvature: [-0.3, 0.3]
    initial_bow: [-0.0005, 0.0005]
control:
  # tight servo tracking: with the tip on the tray the strip follows the gripper's path error,
  # and the mock's servoJ model lags like the real controller does at lookahead 0.1 / gain 300
  lookahead: 0.03
  gain: 1000
