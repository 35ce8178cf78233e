# The terminal law (terminal_law.yaml) with its slope matched too: inside 10 x the
# landing tolerances' inscribed box, every policy stage fits the law's values and its
# Jacobian -K (terminal_law.slope_weight). Used by benchmarks/certified_landing.py to
# compare proved funnels against the law fitted on values only.
terminal_law:
  box_multiple: 10.0
  slope_weight: 1.0
