import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def root():
    return ROOT


def fit_to_law(policy, law, steps: int, lr: float = 3e-3):
    """``steps`` Adam steps of the terminal law's loss alone on ``policy`` (the tests'
    stand-in for a policy trained to follow the law); returns the policy."""
    import torch

    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(1)
    for _ in range(steps):
        loss = law.loss(policy, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy

