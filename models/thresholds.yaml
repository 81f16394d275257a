# written by dlo-cell eval-vision; weights = 1/sigma of each error
weights:
  shape: 2041.3444442637808
  elastica: 3.264972381744283
  tangent: 61.94226991202086
eps: 6.105403244198509
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  sigma:
    shape: 0.0004898732317370644
    elastica: 0.30628130442737733
    tangent: 0.016144064488116772
  quantile: 0.95
  frames: 1015
  dataset: runs/datasets/protocol_clean
  frames_total: 1015
