# The low operating point out of distribution (README: "A low operating point"), exploratory:
# the every-frame polytope majority braking with the driver's steering at margin -0.2 on the
# two-way road, and perfect perception with a strong learner (objects-risk) at its threshold of
# the IND test, each against random braking at its own rate. After `make demo` and
# `lit-safety sweep run experiments/specs/polytope-every-frame.yaml` (about 3 min):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-low-rate-ood.yaml
name: low-rate-ood
data: data/highway-demo
reports: reports
episodes: 100           # 100 paired OOD episodes per filter
seconds: 8
seed: 20000             # the exploratory seeds (README), not a pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ood: [two-way]
filters:
  - {name: none, aggregation: none}
  - {name: every-brake@-0.2, aggregation: majority, correction: brake, margin: -0.2, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: objects-risk, aggregation: objects-risk, rate: 0.17}
  - {name: random-brake:every-brake@-0.2, aggregation: random-brake, rate: "match:every-brake@-0.2"}
  - {name: random-brake:objects-risk, aggregation: random-brake, rate: "match:objects-risk"}
