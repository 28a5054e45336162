# What perfect perception that can only brake buys, with the labels' horizon (1 s) and with
# longer ones: oracle-brake checks u_ref held horizon_s itself, each against random braking at its
# own rate. Exploratory (README: "Braking corrections"). After `make demo`:
#   lit-safety closed-loop --filter experiments/specs/closed-loop-oracle-horizons.yaml
name: oracle-horizons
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
  - {name: oracle-brake, aggregation: oracle-brake}
  - {name: oracle-brake-2s, aggregation: oracle-brake, horizon_s: 2.0}
  - {name: oracle-brake-3s, aggregation: oracle-brake, horizon_s: 3.0}
  - {name: random-brake:oracle-brake, aggregation: random-brake, rate: "match:oracle-brake"}
  - {name: random-brake:oracle-brake-2s, aggregation: random-brake, rate: "match:oracle-brake-2s"}
  - {name: random-brake:oracle-brake-3s, aggregation: random-brake, rate: "match:oracle-brake-3s"}
