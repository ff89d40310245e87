"""Make spconv 2.3's CPU path work, and give right answers, with a CPU-only torch.

1. spconv's ``indice_conv_backward`` (and a few other ops) ask for ``torch.cuda.current_stream()`` before
   checking whether the tensors are on the CPU, which raises "Torch not compiled with CUDA enabled" on CPU-only
   builds (traveller59/spconv#366 fixed the forward pass only). Where CUDA is unavailable, the stream handle they
   want is never used by the CPU kernels, so 0 (the default stream) is what they get instead.
2. ``SpconvOps.scatter_add_cpu``, the last step of every CPU sparse convolution (forward and backward), loses
   additions when torch runs more than one thread: measured on a real scan, a 3 x 3 x 3 convolution left 5 to 16
   of 26,000 output voxels with a contribution missing in each of 8 runs on 2 threads, 0 on 1 thread (the
   symptom of traveller59/spconv#679, "CPU has the same issue"); in isolation it drops additions for every
   channel count, even with distinct indices. On one thread it is exact, and faster than ``torch.index_add_``
   (0.43 against 1.6 ms for 40k x 16 rows), so it runs with torch's thread count set to 1 for the call. The
   gather and the pair generation are exact on any number of threads.
3. Two notices that spconv's calls into torch 2.13 raise on every run, filtered here by their exact text and
   source and nothing else: torch's "is_fx_tracing will return true for both ..." log record (spconv's modules
   ask ``is_fx_tracing``), and spconv.pytorch.core's "Using a non-tuple sequence for multidimensional indexing"
   deprecation (its ``dense()`` indexes with a list; torch still reads it as before).
"""
from __future__ import annotations

import logging
import warnings

import torch

warnings.filterwarnings("ignore", message="Using a non-tuple sequence for multidimensional indexing",
                        category=UserWarning, module=r"spconv\.pytorch\.core")


class _DropFxTracingNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("is_fx_tracing will return true for both")


logging.getLogger("torch.fx._symbolic_trace").addFilter(_DropFxTracingNotice())


def _current_stream() -> int:
    return torch.cuda.current_stream().cuda_stream if torch.cuda.is_available() else 0


class _Ops:
    """``SpconvOps`` with a correct CPU scatter-add; every other attribute is spconv's own."""

    def __init__(self, ops: type):
        self._ops = ops

    def __getattr__(self, name: str):
        return getattr(self._ops, name)

    def scatter_add_cpu(self, out, buffer, indices) -> None:
        """out[indices[i]] += buffer[i], on one thread."""
        threads = torch.get_num_threads()
        if threads == 1:
            return self._ops.scatter_add_cpu(out, buffer, indices)
        torch.set_num_threads(1)
        try:
            self._ops.scatter_add_cpu(out, buffer, indices)
        finally:
            torch.set_num_threads(threads)


def patch() -> None:
    """Idempotent."""
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.ops as ops
    import spconv.pytorch.utils as utils

    if not isinstance(ops.SpconvOps, _Ops):
        ops.SpconvOps = _Ops(ops.SpconvOps)
    if torch.cuda.is_available():
        return
    for mod in (cppcore, ops, utils):
        if getattr(mod, "get_current_stream", None) is not _current_stream:
            mod.get_current_stream = _current_stream


patch()
