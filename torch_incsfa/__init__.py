"""torch-incsfa: incremental slow feature analysis as stateful, no-grad PyTorch layers."""

from . import reference
from .amnesic import NO_AMNESIA, Amnesia
from .ccipca import CCIPCA, ccipca_batch_update, ccipca_update, orthonormalize
from .cimca import cimca_batch_update, cimca_update
from .incsfa import IncSFA

__all__ = [
    "CCIPCA",
    "NO_AMNESIA",
    "Amnesia",
    "IncSFA",
    "ccipca_batch_update",
    "ccipca_update",
    "cimca_batch_update",
    "cimca_update",
    "orthonormalize",
    "reference",
]
__version__ = "0.1.0"
