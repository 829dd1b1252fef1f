"""Polynomial surrogate of the hopper's step map: stance fitted, flight exact.

``model.py`` holds the numba evaluation (outputs, Jacobians, validity
margins) and the HDF5 file format; ``fit.py`` fits the stance polynomials
with scikit-learn and measures them on held-out data.

>>> import numpy as np
>>> from surrogate_hop import surrogate
>>> sur = surrogate.load()                               # the shipped default
>>> Q = np.array([[1.1, 1.2, np.radians(15), 1.0, 1.0]])  # xd, y_rel, theta, Pb, Pt
>>> Y, J, G, JG = sur.evaluate(Q)                        # outputs, dY/dQ, margins, dG/dQ
"""
from .fit import (DEFAULT_CELLS, DEFAULT_DEGREES, MARGINS, FitReport, FitResult, fit_arrays,
                  fit_cells, fit_dataset, parse_cells, read_dataset)
from .model import (FORMAT, FORMAT_VERSION, INPUT_COLUMNS, MARGIN_COLUMNS, OUTPUT_COLUMNS,
                    SAMPLING_COLUMNS, TARGET_COLUMNS, Box, Surrogate, default_path, load)

__all__ = ["load", "Surrogate", "Box", "fit_dataset", "fit_arrays", "fit_cells", "FitReport",
           "FitResult", "read_dataset", "parse_cells", "default_path",
           "FORMAT", "FORMAT_VERSION", "INPUT_COLUMNS", "OUTPUT_COLUMNS", "SAMPLING_COLUMNS",
           "TARGET_COLUMNS", "MARGIN_COLUMNS", "DEFAULT_CELLS", "DEFAULT_DEGREES", "MARGINS"]
