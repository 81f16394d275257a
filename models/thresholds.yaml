# written by dlo-cell eval-vision; weights = 1/sigma of each error
weights:
  shape: 1326.3137156086989
  elastica: 3.973065981438548
  tangent: 36.922279513460296
eps: 6.394558863438067
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  sigma:
    shape: 0.0007539694328962433
    elastica: 0.2516947880231088
    tangent: 0.02708391825145689
  quantile: 0.95
  frames: 1008
  dataset: runs/datasets/protocol_clean
  frames_total: 1015
