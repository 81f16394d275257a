# bench/campaign.py --config bench/campaign_slip.yaml: the mock cell with a grasp that gives way
# in every job's transport (4-8 mm, drawn like the other model errors), to measure the recovery.
base: ../config/mock.yaml
name: campaign-slip
sim:
  bounds:
    grasp_slip: [0.004, 0.008]
