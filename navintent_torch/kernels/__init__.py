"""Fused C++ kernels (optional, built on first use) and their operations on plain tensors.

The lowest layer of the package beside :mod:`navintent_torch.utils`: it imports no model class.
:mod:`.build` compiles and loads ``fused_kernels.cpp``; :mod:`.ops` calls it on tensors and a
:class:`~.ops.TableGeometry`. The model and the filter decide where a kernel applies and fall
back to their tensor paths elsewhere.
"""

from .build import fused_enabled, kernel_available, load_kernel
from .ops import TableGeometry, filter_terms, pf_step, successor_lookup

__all__ = [
    "fused_enabled",
    "kernel_available",
    "load_kernel",
    "TableGeometry",
    "filter_terms",
    "pf_step",
    "successor_lookup",
]
