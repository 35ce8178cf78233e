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


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
HEAP_MMAP_THRESHOLD = 32 * 2 ** 20
"""Blocks up to this size [bytes] come from the heap, not from mmap (glibc's largest setting)."""
HEAP_TRIM_THRESHOLD = 2 ** 30
"""Free memory kept at the heap's top before it is given back to the system [bytes]."""


def retain_freed_memory() -> bool:
    """Lets glibc's malloc keep freed tensor memory for the next allocation, process-wide.

    torch's CPU allocator has no cache: every tensor of more than a few MB is a fresh
    malloc, and glibc serves and frees such blocks with mmap and munmap, so each new
    tensor page-faults its memory in again (the kernel zeroes every page). The verifier's
    enclosures are many [chunk, 31, 300] float64 temporaries (about 10 MB each); with the
    blocks kept in the heap they reuse warm pages (benchmarks/verification.py measures
    both). The cost is that a process's resident size stays at its peak. Returns whether
    the settings took (False where the C library is not glibc: nothing changes there)."""
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # Both, in this order: a fixed trim threshold alone turns off glibc's dynamic mmap
    # threshold and sends every block over 128 kB to mmap.
    return bool(mallopt(_M_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                  HEAP_TRIM_THRESHOLD))


DEVICES = ("cpu", "cuda")
"""The values of ``--device`` and of the ``device`` setting."""


def compute_device(name=None) -> torch.device:
    """The torch device for a ``device`` setting: None or "cpu" (the default), or "cuda"
    (torch's current CUDA device). Raises InputError naming the fix when CUDA is asked for
    and torch sees none, or for another name."""
    from landers.errors import InputError

    if name is None:
        return torch.device("cpu")
    if isinstance(name, torch.device):
        name = name.type
    if name not in DEVICES:
        raise InputError(f"setting device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is visible to torch; use --device cpu")
        # float32 products in full float32, not TF32: the numbers a GPU run gives
        # should differ from a CPU run's by rounding only.
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return torch.device(name)


def module_device(module) -> torch.device:
    """The device of ``module``'s first parameter or buffer (the CPU for an empty one)."""
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return torch.device("cpu")


def to_cpu(obj):
    """``obj`` (a tensor, or dicts, lists and tuples of them, e.g. a state dict or an
    optimizer's) with every tensor copied to the CPU, for files that must load anywhere."""
    if torch.is_tensor(obj):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


@contextlib.contextmanager
def on_device(device: torch.device, *modules):
    """``modules`` moved to ``device`` inside the block and back to the CPU after it (in
    place, as nn.Module.to does), so that what a stage saves and returns lives on the CPU.
    A no-op on the CPU."""
    if device.type == "cpu":
        yield
        return
    for m in modules:
        m.to(device)
    try:
        yield
    finally:
        for m in modules:
            m.to("cpu")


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
