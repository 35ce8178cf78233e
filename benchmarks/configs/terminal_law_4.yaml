# The quick preset with the terminal LQR law on a box 4 x the landing tolerances' inscribed
# box (benchmarks/configs/terminal_law.yaml uses 10 x): a faster law over a smaller box, so
# the policy gives up less fuel over the last decimetres, and a smaller region where it
# follows a law a quadratic can prove. benchmarks/certified_landing.py compares its proved
# funnels (and fuel) with the quick preset's.
terminal_law:
  box_multiple: 4.0
