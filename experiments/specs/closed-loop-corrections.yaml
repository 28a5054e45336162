# Aim, or strength? The demo's polytope majority and the same majority of members trained on every
# frame (experiments/specs/polytope-every-frame.yaml, pool `every`), each with the QP's control and with a
# braking correction (the QP's steering, full braking), each against random braking at its own
# rate; and the every-frame majority braking with the driver's steering (metric: longitudinal).
# Exploratory (README: "Braking corrections"). After `make demo` and
#   lit-safety sweep run experiments/specs/polytope-every-frame.yaml
#   lit-safety closed-loop --filter experiments/specs/closed-loop-corrections.yaml
name: corrections
data: data/highway-demo
reports: reports
episodes: 50            # per scenario type: 100 paired IND episodes per filter
seconds: 8
seed: 20000             # the exploratory seeds (README), not the pre-registered test's
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: polytope-majority, aggregation: majority, members: [{model: dh-polytope-ae-conv, pool: demo}]}
  - {name: polytope-majority-brake, aggregation: majority, correction: brake, members: [{model: dh-polytope-ae-conv, pool: demo}]}
  - {name: every-majority, aggregation: majority, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-majority-brake, aggregation: majority, correction: brake, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: every-majority-brake-long, aggregation: majority, correction: brake, metric: longitudinal, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: random-brake:polytope-majority, aggregation: random-brake, rate: "match:polytope-majority"}
  - {name: random-brake:polytope-majority-brake, aggregation: random-brake, rate: "match:polytope-majority-brake"}
  - {name: random-brake:every-majority, aggregation: random-brake, rate: "match:every-majority"}
  - {name: random-brake:every-majority-brake, aggregation: random-brake, rate: "match:every-majority-brake"}
  - {name: random-brake:every-majority-brake-long, aggregation: random-brake, rate: "match:every-majority-brake-long"}
