"""servoid.core — pure numerics: closed-loop subspace identification from correlation functions.

What lives here: identifier input (:mod:`.signals`), the correlation sums and their windows
(:mod:`.correlation`, :mod:`.sliding`, :mod:`.windows`), the method (:mod:`.subspace`, its compiled loops
:mod:`.kernels`, :mod:`.identify`), trust: judging, resampling, structure selection (:mod:`.judge`,
:mod:`.resample`, :mod:`.trust`), the model and its views (:mod:`.model`, :mod:`.statespace`, :mod:`.lti`),
physical parameters (:mod:`.physical`), the open- and closed-loop baselines (:mod:`.moesp`, :mod:`.sopim`,
:mod:`.simpca`, :mod:`.pbsid`), the sample aligner (:mod:`.align`), the bus contract (:mod:`.wire`) and the
error tree (:mod:`.errors`).

May import: numpy, scipy and numba (which compiles :mod:`.kernels` and caches it on disk) only — no other
I/O, no servoid floor above. docs/method.md states the method as implemented.
"""

from servoid.core.correlation import CorrelationAccumulator, Correlations, RawSums, combine_correlations, correlations
from servoid.core.errors import DataShapeError, ServoIdError
from servoid.core.identify import METHODS, identify
from servoid.core.lti import frequency_response_error, pole_summary, simulate, to_continuous
from servoid.core.statespace import frequency_response
from servoid.core.model import STATUSES, Model
from servoid.core.pbsid import identify_pbsid
from servoid.core.physical import TEMPLATES, PhysicalFit, fit_physical, jackknife_physical
from servoid.core.signals import Signals
from servoid.core.simpca import identify_simpca
from servoid.core.sliding import SlidingCorrelations
from servoid.core.sopim import identify_sopim
from servoid.core.subspace import CorrConfig, identify_correlations

__all__ = [
    "CorrConfig", "CorrelationAccumulator", "Correlations", "DataShapeError", "METHODS", "Model",
    "PhysicalFit", "RawSums", "STATUSES", "ServoIdError", "Signals", "SlidingCorrelations", "TEMPLATES",
    "combine_correlations", "correlations",
    "fit_physical", "frequency_response", "frequency_response_error", "identify", "identify_correlations",
    "identify_pbsid", "identify_simpca", "identify_sopim", "jackknife_physical", "pole_summary", "simulate",
    "to_continuous",
]
