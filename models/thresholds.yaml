# written by dlo-cell eval-vision; weights = 1/sigma of each error
weights:
  shape: 2041.3447503096777
  elastica: 9.352641424241465
  tangent: 62.27616758784111
eps: 6.615112205153363
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  sigma:
    shape: 0.0004898731582934716
    elastica: 0.10692166572408754
    tangent: 0.016057507048575056
  quantile: 0.95
  frames: 1015
  dataset: runs/datasets/protocol_clean
  frames_total: 1015
