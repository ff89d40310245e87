"""Make spconv 2.3's CPU path work with a CPU-only torch.

spconv's ``indice_conv_backward`` (and a few other ops) ask for ``torch.cuda.current_stream()`` before checking
whether the tensors are on the CPU, which raises "Torch not compiled with CUDA enabled" on CPU-only builds
(traveller59/spconv#366 fixed the forward pass only). Where CUDA is unavailable, the stream handle they want is
never used by the CPU kernels, so 0 (the default stream) is what they get instead.
"""
from __future__ import annotations

import torch


def _current_stream() -> int:
    return torch.cuda.current_stream().cuda_stream if torch.cuda.is_available() else 0


def patch() -> None:
    """Idempotent; a no-op where CUDA is available."""
    if torch.cuda.is_available():
        return
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.ops as ops
    import spconv.pytorch.utils as utils

    for mod in (cppcore, ops, utils):
        if getattr(mod, "get_current_stream", None) is not _current_stream:
            mod.get_current_stream = _current_stream


patch()
