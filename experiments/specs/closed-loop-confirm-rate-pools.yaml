# A pre-registered test, committed before it was first run: does the low operating point's aim
# beat random braking for the recipe, once each training's operating point is set by rate?
# The pre-registered test over four pools at one margin (closed-loop-confirm-low-rate-pools.yaml,
# 1,000 episodes, seeds 100000) found -0.016 [-0.034, +0.003] pooled, sign-flip p = 0.099, not
# significant; three pools gained -0.018 to -0.021 and every-s3, whose margin of -0.2 intervened
# at half the others' rate (0.036 of steps against 0.068-0.075), -0.004. Here each pool's margin
# is the one at which its filter flags 0.10 of its own training frames (margin: rate:0.1): -0.199
# for `every` (its -0.2 of the earlier tests), -0.173, -0.182 and -0.159 for every-s1..s3.
# The claim, decided on seeds never driven before (110000), 1,600 IND episodes:
#   the pooled failure difference against random braking at each pool's own closed-loop rate
#   (per episode, averaged over the four pools, resampled by episode) is below 0: its interval
#   excludes 0 and the sign-flip p < 0.05.
# Each pool's own test (McNemar) is reported beside it, as context. If the true pooled gap is
# 2 points, 1,600 episodes give about 75 % power; if it is 3, about 98 %.
# Make the three other pools first (about 30 s each on 2 cores):
#   for s in 1 2 3; do lit-safety sweep run experiments/specs/polytope-every-frame.yaml --seed $s; done
#   lit-safety closed-loop --filter experiments/specs/closed-loop-confirm-rate-pools.yaml  (about 100 min)
name: confirm-rate-pools
data: data/highway-demo
reports: reports
episodes: 800           # per scenario type: 1,600 paired IND episodes per filter and pool
seconds: 8
seed: 110000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - name: every-brake@rate0.1
    aggregation: majority
    correction: brake
    margin: rate:0.1
    members: [{model: dh-polytope-ae-conv}]
    pools: [every, every-s1, every-s2, every-s3]
  - {name: random-brake, aggregation: random-brake, rate: "match:every-brake@rate0.1"}
