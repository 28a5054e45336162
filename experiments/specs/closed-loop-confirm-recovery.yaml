# A pre-registered confirmation, committed before it was first run: does the one learned filter
# chosen on other seeds, the majority of the every-frame dh-polytope ae-conv pool (`every`) with
# `correction: recovery`, fail less often than the same intervention at random at its own rate?
#   chosen on seeds 20000 (100 IND episodes, experiments/specs/closed-loop-recovery.yaml, 2026-12-20:
#   -0.11 [-0.19, -0.04], 2 to 13 discordant, McNemar p = 0.007; against random braking at
#   its rate 0.00 [-0.06, +0.06], 5 to 5, with +28.0 [+21.8, +34.3] m of progress);
#   decided here, on seeds never driven before (60000), by the platform's rule: the paired
#   interval, resampled by episode, excludes 0 and McNemar's exact p < 0.05. Nothing below is
#   tuned on it. The claims, in order:
#   1. fewer failures than random recovery at its rate (the primary claim);
#   2. fewer failures than no filter;
#   3. fewer failures than random braking at its rate (issue 10's matched baseline; on the
#      exploratory seeds it was a tie), and, failures aside, more progress than it.
#   oracle-recovery is context (perfect perception with the same correction), not a claim.
# Run after `make demo` and `lit-safety sweep run experiments/specs/polytope-every-frame.yaml`
# (about 10 min on 2 cores):
#   lit-safety closed-loop --filter experiments/specs/closed-loop-confirm-recovery.yaml
name: confirm-recovery
data: data/highway-demo
reports: reports
episodes: 100           # per scenario type: 200 paired IND episodes per filter
seconds: 8
seed: 60000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: box
scenario_types:
  ind: [highway, merge]
filters:
  - {name: none, aggregation: none}
  - {name: every-majority-recovery, aggregation: majority, correction: recovery, members: [{model: dh-polytope-ae-conv, pool: every}]}
  - {name: random-recovery:every-majority-recovery, aggregation: random-brake, correction: recovery, rate: "match:every-majority-recovery"}
  - {name: random-brake:every-majority-recovery, aggregation: random-brake, rate: "match:every-majority-recovery"}
  - {name: oracle-recovery, aggregation: oracle-brake, correction: recovery}
