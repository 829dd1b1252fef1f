"""How much room the plans keep for a plant that is not the model.

Robust MPC tightens the constraints a plan is held to by what the
disturbance can do before the next replan, more for steps further ahead
(a tube around the nominal plan). Here the disturbance is not known in
advance, so the planner measures it: after every executed step it
compares the apex the plant reached with the one the check predicted on
the nominal exact map. On the nominal plant that error is zero to the
integrator's tolerance and nothing is tightened; on a noisy or biased
plant it is not, and the tightening grows with it:

- every foothold after the first keeps ``backoff_gain`` times the
  estimated apex error (speed plus height) more inside its safe interval
  (at most ``backoff_max``), on top of the fixed ``foothold_backoff``
  (applied to the start's boxes by ``regions.Regions.start_bounds``);
- the executed step's next apex must be viable (``recovery.viable``) under
  a disturbance of ``viability_sigmas`` times the estimated error.

The error scale is robust to a single push: 1.4826 times the median of the
absolute errors of the last ERROR_WINDOW steps (the standard deviation, for
Gaussian errors).
"""
from collections import deque

import numpy as np


ERROR_WINDOW = 8        # steps the error scale is estimated over
MAD_TO_SIGMA = 1.4826   # median absolute deviation -> standard deviation (Gaussian)


class DisturbanceEstimate:
    """The scale of the apex prediction errors (xd, y) seen so far."""

    def __init__(self, window=ERROR_WINDOW):
        self._errors = deque(maxlen=window)

    def add(self, predicted, measured):
        """One executed step: the apex the check predicted, and the one measured."""
        e = np.asarray(measured, dtype=float)[1:] - np.asarray(predicted, dtype=float)[1:]
        if np.all(np.isfinite(e)):
            self._errors.append(np.abs(e))

    @property
    def sigma(self):
        """(sigma_xd, sigma_y); zeros before any step."""
        if not self._errors:
            return np.zeros(2)
        return MAD_TO_SIGMA * np.median(np.array(self._errors), axis=0)


def backoffs(options, sigma):
    """(first foothold, later footholds) back-off for an error scale ``sigma``."""
    b0, b1 = options.foothold_backoff
    extra = options.backoff_gain * float(sigma[0] + sigma[1])
    return b0, min(b1 + extra, max(b1, options.backoff_max))


def viability_margin(options, sigma):
    """The disturbance (dxd, dy) the next apex must absorb."""
    fixed = np.array(options.viability_margin)
    return tuple(float(v) for v in np.maximum(fixed, options.viability_sigmas * np.asarray(sigma)))
