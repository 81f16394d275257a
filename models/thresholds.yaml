# written by dlo-cell eval-vision; weights = 1/sigma of each error
weights:
  shape: 2041.4490504465937
  elastica: 8.827033502427733
  tangent: 62.232698531791954
eps: 6.5397882788373645
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  sigma:
    shape: 0.0004898481300727231
    elastica: 0.11328834310246653
    tangent: 0.016068723092397222
  quantile: 0.95
  frames: 1015
  dataset: runs/datasets/protocol_clean
  frames_total: 1015
