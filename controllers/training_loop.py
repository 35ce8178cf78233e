"""Loop mechanics shared by the training stages: progress bars, a wall-clock cap and
keeping the best weights seen so far.

Stages end by counts (epochs, steps, episodes); the cap is only a safety net, so a
run gives the same numbers on a busy machine as on an idle one.
"""

from __future__ import annotations

import contextlib
import math
import time

import torch

from tqdm.auto import tqdm


@contextlib.contextmanager
def torch_threads(count: int):
    """torch's intra-op thread count set to ``count`` inside the block, restored after.

    For work made of many small operations (the RK4 rollouts: batches of a few hundred
    states through 100-wide layers), where a second thread costs more in synchronisation
    than it gains; the README's benchmark table gives the measured effect."""
    old = torch.get_num_threads()
    if count == old:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(old)


_LABEL = {"prefix": "", "position": None}


def label_progress_bars(prefix: str, position: int) -> None:
    """Makes this process's bars start with ``prefix`` and draw on terminal line
    ``position``, so that processes running side by side do not overwrite each other."""
    _LABEL.update(prefix=prefix, position=int(position))


def progress_bar(total: int, desc: str, enabled: bool = True, initial: int = 0, unit: str = "it") -> tqdm:
    """A tqdm bar that draws nothing when ``enabled`` is false."""
    return tqdm(total=total, desc=_LABEL["prefix"] + desc, initial=initial, unit=unit, disable=not enabled,
                position=_LABEL["position"])


class Deadline:
    """A wall-clock cap of ``minutes`` from construction."""

    def __init__(self, minutes: float):
        self.start = time.perf_counter()
        self.limit = 60.0 * float(minutes)

    def elapsed(self) -> float:
        """Seconds since the start."""
        return time.perf_counter() - self.start

    def passed(self) -> bool:
        return self.elapsed() > self.limit


class BestWeights:
    """A copy of ``module``'s state at the lowest score offered so far (lower is better).

    ``offer`` with a NaN score never counts as an improvement."""

    def __init__(self, module, score: float = math.inf, step: int = 0):
        self.module = module
        self.score = score
        self.step = step
        self.state = self._copy()

    def _copy(self) -> dict:
        return {k: v.clone() for k, v in self.module.state_dict().items()}

    def offer(self, score: float, step: int) -> bool:
        """Keeps the module's current state when ``score`` beats the best; True if it did."""
        if score < self.score:
            self.score, self.step, self.state = score, step, self._copy()
            return True
        return False

    def restore(self) -> None:
        """Loads the best state back into the module."""
        self.module.load_state_dict(self.state)
