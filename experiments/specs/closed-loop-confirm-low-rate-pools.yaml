# A pre-registered test, committed before it was first run: is the low operating point's gain
# the recipe's, or one training's? The pre-registered replication
# (closed-loop-replicate-low-rate.yaml, 1,200 episodes, seeds 80000) found the every-frame
# majority braking at margin -0.2 failing 3.1 points less often than random braking at its
# rate (-0.031 [-0.053, -0.010], p = 0.005), on one pool (`every`). The exploratory check over
# four pools of the same sweep (closed-loop-low-rate-pools.yaml, 200 episodes, seeds 90000)
# found +0.015 [-0.028, +0.060] pooled, sign-flip p = 0.55, and +0.01 for `every` itself.
# This test decides it: the same filter over the four pools, 1,000 IND episodes on seeds never
# driven before (100000), each pool against random braking at its own rate. The claim:
#   the pooled failure difference (per episode, averaged over the four pools, resampled by
#   episode) is below 0: its interval excludes 0 and the sign-flip p < 0.05.
# Each pool's own test (McNemar) is reported beside it, as context. If the true pooled gap is
# 3 points, 1,000 episodes give about 90 % power; if it is 1.5, about 30 %.
# Make the three other pools first (about 30 s each on 2 cores):
#   for s in 1 2 3; do lit-safety sweep run experiments/specs/polytope-every-frame.yaml --seed $s; done
#   lit-safety closed-loop --filter experiments/specs/closed-loop-confirm-low-rate-pools.yaml  (about 45 min)
name: confirm-low-rate-pools
data: data/highway-demo
reports: reports
episodes: 500           # per scenario type: 1,000 paired IND episodes per filter and pool
seconds: 8
seed: 100000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - name: every-brake@-0.2
    aggregation: majority
    correction: brake
    margin: -0.2
    members: [{model: dh-polytope-ae-conv}]
    pools: [every, every-s1, every-s2, every-s3]
  - {name: random-brake, aggregation: random-brake, rate: "match:every-brake@-0.2"}
