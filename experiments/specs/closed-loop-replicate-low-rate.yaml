# A pre-registered replication, committed before it was first run, powered for the effect that
# closed-loop-confirm-low-rate.yaml measured: the same filter, the same rule, three times the
# episodes, on seeds never driven before (80000).
#   closed-loop-confirm-low-rate.yaml (400 IND episodes, seeds 70000, 2026-12-20): the
#   every-frame majority braking at margin -0.2 failed in 36.0 % against 39.0 % for random
#   braking at its rate: -0.030 [-0.065, +0.003], 17 to 29 discordant, McNemar p = 0.10, not
#   significant. Its discordant pairs were 11.5 % of episodes; if the true gap is 3 points,
#   1,200 episodes give about 138 discordant pairs split 51 to 87, McNemar p about 0.002, and
#   about 85 % power to reach p < 0.05. That test's verdict stands as it was; this one asks
#   whether a gap of that size is there.
# Decided by the platform's rule: the paired interval, resampled by episode, excludes 0 and
# McNemar's exact p < 0.05. The claims, in order:
#   1. fewer failures than random braking at its rate (issue 10's matched baseline);
#   2. fewer failures than no filter.
# Run after `make demo` and `lit-safety sweep run experiments/specs/polytope-every-frame.yaml`
# (about 25 min on 2 cores):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-replicate-low-rate.yaml
name: replicate-low-rate
data: data/highway-demo
reports: reports
episodes: 600           # per scenario type: 1,200 paired IND episodes per filter
seconds: 8
seed: 80000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: every-brake@-0.2, aggregation: majority, correction: brake, margin: -0.2, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: random-brake:every-brake@-0.2, aggregation: random-brake, rate: "match:every-brake@-0.2"}
