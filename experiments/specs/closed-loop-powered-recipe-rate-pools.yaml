# A pre-registered test, committed before it was first run (issue 34, item 5): does the aim of
# the platform's recipe beat random braking at the same rate, at a size that can see it?
# The seventh test (closed-loop-recipe-rate-pools.yaml, 200 IND episodes) estimated, pooled
# over four every-frame polytope pools of the recipe at margin: rate:0.1, -0.044 [-0.084,
# -0.005] against random braking matched to each pool's rate: an estimate, not a claim. Its
# per-episode spread of the pooled difference was 0.285 (measured on its episodes), so:
#   800 episodes: standard error 0.010, minimum detectable difference (alpha 0.05, power 0.8)
#   0.028; power 0.99 for a true gap of 0.044, 0.85 for 0.03, 0.51 for 0.02.
# The claim, decided on 800 IND episodes on seeds never driven before (150000):
#   pooled over the four recipe pools (per episode, the failure difference averaged over the
#   pools, resampled by episode), the recipe filter fails less often than random braking at
#   each pool's own closed-loop rate: the interval lies below 0 and the sign-flip p < 0.05.
# Each pool's own paired test (McNemar) is reported beside it, as context, and no filter as a
# reference (the gap to it is an estimate here).
# The pools: the seventh test's (every-recipe, every-recipe-s1..s3), trained on 2026-12-22 on
# an AMD EPYC family 25 model 1 (Zen 3, 2 cores, AVX2) from a fresh clone's `make demo`:
#   lit-safety sweep run experiments/specs/polytope-every-frame-recipe.yaml   (and --seed 1..3)
#   lit-safety closed-loop --filter experiments/specs/closed-loop-powered-recipe-rate-pools.yaml
name: powered-recipe-rate-pools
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
    pools: [every-recipe, every-recipe-s1, every-recipe-s2, every-recipe-s3]
  - {name: random-brake:recipe, aggregation: random-brake, rate: "match:recipe@rate0.1"}
