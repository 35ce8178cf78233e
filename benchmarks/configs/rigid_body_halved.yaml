# Every count of the rigid body's quick preset halved, the point mass unchanged: the
# settings under which `pinpoint run --lander both` comes near 20 minutes on 2 cores.
# benchmarks/main_job.py gives its stage times; its report, the targets it misses:
#   pinpoint run --lander both --out runs/half --config benchmarks/configs/rigid_body_halved.yaml
data:
  trajectories_by_lander: {rigid-body: 180}   # the preset: 360
by_lander:
  rigid-body:
    data: {terminal_trajectories: 30}         # 60
    refinement: {steps: 300}                  # 600
    constrained: {max_episodes: 100}          # 200
    local_decay: {steps: 1000}                # 2,000
    polish: {steps: 200}                      # 400
    verification: {budget_minutes: 1.5}       # 2
