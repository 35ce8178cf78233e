# The terminal law (terminal_law.yaml) weighed ten times more, values and slope, against
# each stage's own loss: the policy then follows u = u_eq - K x inside 10 x the landing
# tolerances' box closely (its Jacobian at the target is the law's), which the proofs of
# the quadratic candidates need, at a large fuel cost (benchmarks/jacobian_funnel.py and
# the report's Monte Carlo give both).
terminal_law:
  box_multiple: 10.0
  weight: 10.0
  slope_weight: 10.0
