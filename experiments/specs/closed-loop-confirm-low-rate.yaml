# A pre-registered confirmation, committed before it was first run: does a learned vision filter
# that brakes rarely and precisely fail less often than random braking at its own rate (issue
# 10's matched baseline)? The filter, chosen on other seeds: the majority of the every-frame
# dh-polytope ae-conv pool (`every`), braking fully with the driver's steering where it
# intervenes (`correction: brake`, `metric: longitudinal`), at margin -0.2 (rows ask
# a·u + b >= -0.2: it intervenes only where the members are confident).
#   chosen on seeds 20000 (100 IND episodes, experiments/specs/closed-loop-low-rate.yaml, 2026-12-20, the
#   best of margins -0.2, -0.35 and -0.5): 36 % against 45 % for random braking at its rate
#   (0.067 of steps), -0.09 [-0.18, -0.02], 4 to 13 discordant, McNemar p = 0.049;
#   decided here, on seeds never driven before (70000), by the platform's rule: the paired
#   interval, resampled by episode, excludes 0 and McNemar's exact p < 0.05. Nothing below is
#   tuned on it. The claims, in order:
#   1. fewer failures than random braking at its rate (the primary claim);
#   2. fewer failures than no filter;
#   3. perfect perception with a strong learner (objects-risk, the top 0.17 of the training
#      frames' risk, full braking) fails less often than random braking at its rate; and,
#      context only, not a claim: the vision filter against objects-risk.
#   Off-road and corner steps are reported; by construction (the driver's steering) none.
# Run after `make demo` and `lit-safety sweep run experiments/specs/polytope-every-frame.yaml`
# (about 12 min on 2 cores):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-confirm-low-rate.yaml
name: confirm-low-rate
data: data/highway-demo
reports: reports
episodes: 200           # per scenario type: 400 paired IND episodes per filter
seconds: 8
seed: 70000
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
  - {name: objects-risk, aggregation: objects-risk, rate: 0.17}
  - {name: random-brake:objects-risk, aggregation: random-brake, rate: "match:objects-risk"}
