"""Pinpoint certification: Lyapunov candidates, V_dot, NNLF and constrained training,
sampled and SOS certificates, Monte Carlo, reports and the CLI."""
