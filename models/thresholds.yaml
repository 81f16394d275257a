# written by dlo-cell thresholds, from sessions of nominal placements; weights = 1/sigma of each error
weights:
  shape: 1284.5321146747585
  elastica: 82.18031150240725
  tangent: 80.39502336983082
eps: 21.232511851650955
n_frames: 3
model_sha256: 5aeed87e9576c79fc169f4c943ed50e53f5e84c9a6e0b0d401cde03839856751
stats:
  method: sessions
  sigma:
    shape: 0.0007784935764359604
    elastica: 0.012168364681493179
    tangent: 0.012438580873343732
  margin: 1.25
  elastica_min_k: 0.15
  frames: 5019
  sessions: 20
  weighted_p95: 7.718474363240115
  weighted_max: 25.743915714926672
  run_levels:
    campaign-000-steak-left.mcap: 5.9268
    campaign-001-salmon-left.mcap: 9.2396
    campaign-002-bass_fillet-left.mcap: 4.4875
    campaign-003-yellow_cheese-left.mcap: 7.4655
    campaign-004-steak-right.mcap: 15.8028
    campaign-005-salmon-left.mcap: 6.1306
    campaign-006-bass_fillet-right.mcap: 4.8782
    campaign-007-yellow_cheese-left.mcap: 7.3847
    campaign-008-steak-left.mcap: 6.4461
    campaign-009-salmon-left.mcap: 7.2348
    campaign-010-bass_fillet-left.mcap: 7.1531
    campaign-011-yellow_cheese-right.mcap: 8.1455
    campaign-012-steak-left.mcap: 6.731
    campaign-013-salmon-right.mcap: 16.986
    campaign-014-bass_fillet-right.mcap: 5.0344
    campaign-015-yellow_cheese-right.mcap: 8.112
    campaign-016-steak-left.mcap: 10.7585
    campaign-017-salmon-right.mcap: 6.1777
    campaign-018-bass_fillet-left.mcap: 4.7069
    campaign-019-yellow_cheese-left.mcap: 7.5508
  session_dirs:
  - runs/camp_s6a
