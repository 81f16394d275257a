# `make demo`: the mock cell of mock.yaml with one more model error, a grasp that gives way.
# While the transport carries the strip through the air, 6 mm of it slides out of the fingers
# (a wet fillet in a parallel gripper). The plan's touch was made for the length LOAD measured:
# the cell sees the longer strip, brings the arm to rest, measures it again and re-plans the
# transport for it (one recovery), then places it. The strip also curls: 0.1 rad over its length
# against the plan's stage II bow (real food is never straight). LOAD measures the curl and turns
# the wrist by pi so that the curl agrees with the planned bow.
base: mock.yaml
name: demo
sim:
  model_error:
    grasp_slip: 0.006
    rest_curvature: -0.1
