# The quick preset with the terminal LQR law (controllers/terminal_law.py): every policy
# stage imitates u = u_eq - K x inside 10 x the landing tolerances' inscribed box, and the
# verifier's quadratic_lqr candidate is that law's Riccati S. Used by
# benchmarks/certified_landing.py to compare proved funnels (and the fuel they cost)
# against the quick preset, which trains without the law.
terminal_law:
  box_multiple: 10.0
