# Is the low operating point's gain the recipe's, or one training's? The every-frame majority
# braking with the driver's steering at margin -0.2 (the filter of the pre-registered low-rate
# tests) over four pools of experiments/specs/polytope-every-frame.yaml trained with different seeds, each
# against random braking at its own rate, and pooled over the pools (a sign-flip test on the
# per-episode differences). Exploratory (README: "A low operating point"), on seeds no other
# spec drives (90000). Make the three other pools first (about 30 s each on 2 cores):
#   for s in 1 2 3; do lit-safety sweep run experiments/specs/polytope-every-frame.yaml --seed $s; done
#   lit-safety closed-loop --filter experiments/specs/closed-loop-low-rate-pools.yaml    (about 15 min)
name: low-rate-pools
data: data/highway-demo
reports: reports
episodes: 100           # per scenario type: 200 paired IND episodes per filter and pool
seconds: 8
seed: 90000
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
