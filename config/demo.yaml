# `make demo`: the mock cell of mock.yaml with one more model error, a grasp that gives way.
# While the transport carries the strip through the air, 6 mm of it slides out of the fingers
# (a wet fillet in a parallel gripper). The plan's touch was made for the length LOAD measured:
# the cell sees the longer strip, brings the arm to rest, measures it again and re-plans the
# transport for it (one recovery), then places it.
base: mock.yaml
name: demo
sim:
  model_error:
    grasp_slip: 0.006
