# Does aim pay at a low operating point? A filter that brakes rarely, where it is confident,
# against random braking at its own rate: the every-frame majority (pool `every`) braking with
# the driver's steering at margins -0.2, -0.35 and -0.5, and perfect perception with a strong
# learner (objects-risk: the report's objects-gbm reading the live scene) at the top 0.17 and
# 0.27 of the training frames' risk, and with the recovery correction.
# Exploratory (README: "A low operating point"). After `make demo` and
#   lit-safety sweep run experiments/specs/polytope-every-frame.yaml
#   lit-safety closed-loop --filter experiments/specs/closed-loop-low-rate.yaml     (about 11 min)
name: low-rate
data: data/highway-demo
reports: reports
episodes: 50            # per scenario type: 100 paired IND episodes per filter
seconds: 8
seed: 20000             # the exploratory seeds (README), not a pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: every-brake@-0.2, aggregation: majority, correction: brake, margin: -0.2, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-brake@-0.35, aggregation: majority, correction: brake, margin: -0.35, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-brake@-0.5, aggregation: majority, correction: brake, margin: -0.5, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: objects-risk-0.17, aggregation: objects-risk, rate: 0.17}
  - {name: objects-risk-0.27, aggregation: objects-risk, rate: 0.27}
  - {name: objects-risk-recovery, aggregation: objects-risk, rate: 0.27, correction: recovery}
  - {name: random-brake:every-brake@-0.2, aggregation: random-brake, rate: "match:every-brake@-0.2"}
  - {name: random-brake:every-brake@-0.35, aggregation: random-brake, rate: "match:every-brake@-0.35"}
  - {name: random-brake:every-brake@-0.5, aggregation: random-brake, rate: "match:every-brake@-0.5"}
  - {name: random-brake:objects-risk-0.17, aggregation: random-brake, rate: "match:objects-risk-0.17"}
  - {name: random-brake:objects-risk-0.27, aggregation: random-brake, rate: "match:objects-risk-0.27"}
  - {name: random-brake:objects-risk-recovery, aggregation: random-brake, rate: "match:objects-risk-recovery"}
  - {name: random-recovery:objects-risk-recovery, aggregation: random-brake, correction: recovery, rate: "match:objects-risk-recovery"}
