"""torch-incsfa: incremental slow feature analysis as stateful, no-grad PyTorch layers."""

from . import backends, distributed, functional, lineage, reference
from .amnesic import NO_AMNESIA, Amnesia
from .ccipca import CCIPCA, ccipca_batch_update, ccipca_update, orthonormalize
from .cimca import cimca_batch_update, cimca_update
from .directions import FewerDirectionsWarning
from .expansion import QuadraticExpansion, quadratic_features
from .fourier import RandomFourierFeatures
from .hyper import CIMCA, CCIPCAHyper, IncSFAHyper
from .incsfa import IncSFA
from .rbf import RadialBasisGrid
from .receptive_fields import ReceptiveFields, field_index
from .state import CCIPCAState, IncSFAState

__all__ = [
    "CCIPCA",
    "CIMCA",
    "NO_AMNESIA",
    "Amnesia",
    "CCIPCAHyper",
    "CCIPCAState",
    "FewerDirectionsWarning",
    "IncSFA",
    "IncSFAHyper",
    "IncSFAState",
    "QuadraticExpansion",
    "RadialBasisGrid",
    "RandomFourierFeatures",
    "ReceptiveFields",
    "backends",
    "ccipca_batch_update",
    "ccipca_update",
    "cimca_batch_update",
    "cimca_update",
    "distributed",
    "field_index",
    "functional",
    "lineage",
    "orthonormalize",
    "quadratic_features",
    "reference",
]
__version__ = "0.2.0.dev0"
