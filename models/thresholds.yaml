# written by dlo-cell eval-vision; weights = 1/sigma of each error
weights:
  shape: 335.3275182930375
  elastica: 1.0763027715982794
  tangent: 17.5163562315656
eps: 5.62842266847533
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  sigma:
    shape: 0.0029821590697072333
    elastica: 0.9291065919258278
    tangent: 0.05708949891062022
  quantile: 0.95
  frames: 232
  dataset: runs/datasets/live_default
  frames_total: 300
