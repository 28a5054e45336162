# The ninth pre-registered test, committed before it was first run (issue 34, item 5): the
# eighth test (closed-loop-powered-recipe-rate-pools.yaml) asked the same question of the
# recipe's pools before the moving average, on 800 IND episodes (seeds 150000), and found
# -0.015 [-0.037, +0.005] against random braking at each pool's rate: not significant. The
# members have changed since: DH and dh-polytope keep a moving average of their weights (ema
# 0.97), which raised the hyperplane pools' offline accuracy by about a point. Does that move
# the filter's aim?
# The claim, decided on the same 800 IND episodes as the eighth (seeds 150000; the members were
# chosen offline and never saw these episodes), pooled over four every-frame polytope pools of
# the recipe with the moving average (every-ema, every-ema-s1..s3), each at margin: rate:0.1:
#   the filter fails less often than random braking at each pool's own closed-loop rate: the
#   interval of the per-episode failure difference averaged over the pools (resampled by
#   episode) lies below 0, and the sign-flip p < 0.05.
# Power, from the eighth test's observed spread of the pooled per-episode difference (0.298):
#   standard error 0.0105, minimum detectable difference (alpha 0.05, power 0.8) 0.030; power
#   0.81 for a true gap of 0.030, 0.48 for 0.020 and 0.16 for 0.010. A gap the size of the
#   eighth's estimate (0.015) would be found in 3 of 10 such runs.
# Estimates beside it, not claims: each pool's own McNemar test; the gap to no filter; and the
# change from the eighth's pools on the same episodes (paired by episode; those pools were
# trained on a Zen 3 AVX2 machine, these on a Zen 5 AVX-512 one, so the change mixes the
# recipe with the machine's training draw).
# The pools, trained on 2026-12-25 on an AMD EPYC family 26 model 2 (Zen 5, 2 cores, AVX512):
#   lit-safety sweep run experiments/specs/polytope-every-frame-ema.yaml   (and --seed 1..3)
#   lit-safety closed-loop --filter experiments/specs/closed-loop-ema-rate-pools.yaml
name: ema-rate-pools
data: data/highway-demo
reports: reports
episodes: 400           # per scenario type: 800 paired IND episodes per filter and pool
seconds: 8
seed: 150000
workers: 2
stall_fraction: 0.5
fallback: brake
metric: longitudinal
scenario_types:
  ind: [highway, merge]
filters:
  - name: recipe@rate0.1
    aggregation: majority
    correction: brake
    margin: rate:0.1
    members: [{model: dh-polytope-ae-conv}]
    pools: [every-ema, every-ema-s1, every-ema-s2, every-ema-s3]
  - {name: random-brake:recipe, aggregation: random-brake, rate: "match:recipe@rate0.1"}
