"""The plant: what executes a checked step (docs/model.md, "Model, check
and plant").

The planner plans on its model and the check runs the commanded step on
the nominal exact map; the plant is the hopper itself. ``Plant()`` is the
nominal exact map. Any other plant differs from the model the way a real
hopper does: another leg gain, actuators that over- or under-deliver,
noise on the measured apex, pushes. A controller is judged by what the
plant does.
"""
from dataclasses import dataclass

import numpy as np

from .. import checks, exact
from ..errors import SurrogateHopError

SCALE_RANGE = (0.5, 1.5)    # force and angle scales a plant may have
BETA_RANGE = (1.0, 400.0)   # leg gains a plant may have
NOISE_MAX = 0.5             # largest apex noise sigma (the speed is about 1.1)
PUSH_MAX = 1.0              # largest push on the apex speed


@dataclass(frozen=True)
class Plant:
    """A hopper that may differ from the planner's model.

    Parameters
    ----------
    beta : float
        The plant's leg gain; the planner and its check keep their own.
    force_scale, angle_scale : float
        The executed Pb and Pt, and theta, are the commanded ones times these.
    apex_noise : float or (float, float)
        Standard deviation of Gaussian noise added to the apex speed xd and
        height y after every executed step (one value for both, or a pair).
    pushes : tuple of (x, dxd)
        At the first apex at or past x, the speed xd changes by dxd.
    seed : int
        The noise stream: a run is reproducible from its plant.
    """
    beta: float = exact.BETA
    force_scale: float = 1.0
    angle_scale: float = 1.0
    apex_noise: object = 0.0
    pushes: tuple = ()
    seed: int = 0

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)
        set_("beta", checks.real_number(self.beta, "plant beta", *BETA_RANGE))
        set_("force_scale", checks.real_number(self.force_scale, "plant force_scale",
                                               *SCALE_RANGE))
        set_("angle_scale", checks.real_number(self.angle_scale, "plant angle_scale",
                                               *SCALE_RANGE))
        noise = self.apex_noise
        pair = noise if isinstance(noise, (tuple, list, np.ndarray)) else (noise, noise)
        if len(pair) != 2:
            raise SurrogateHopError(f"plant apex_noise must be a number or a pair "
                                    f"(sigma_xd, sigma_y), got {noise!r}")
        set_("apex_noise", tuple(checks.real_number(s, "plant apex_noise", 0.0, NOISE_MAX)
                                 for s in pair))
        pushes = []
        for p in self.pushes:
            if not isinstance(p, (tuple, list)) or len(p) != 2:
                raise SurrogateHopError(f"a plant push is a pair (x, dxd), got {p!r}")
            pushes.append((checks.real_number(p[0], "plant push position", 0.0, 1e6),
                           checks.real_number(p[1], "plant push dxd", -PUSH_MAX, PUSH_MAX)))
        set_("pushes", tuple(sorted(pushes)))
        set_("seed", checks.seed(self.seed, "plant seed"))

    @property
    def nominal(self):
        """True if this plant is the nominal exact map."""
        return self == Plant()

    def describe(self):
        """One line: how this plant differs from the nominal one."""
        parts = []
        if self.beta != exact.BETA:
            parts.append(f"leg gain {self.beta:g}")
        if self.force_scale != 1.0:
            parts.append(f"forces x{self.force_scale:g}")
        if self.angle_scale != 1.0:
            parts.append(f"leg angle x{self.angle_scale:g}")
        if self.apex_noise != (0.0, 0.0):
            sx, sy = self.apex_noise
            parts.append(f"apex noise sigma {sx:g}" + (f"/{sy:g}" if sy != sx else "")
                         + f" (seed {self.seed})")
        parts += [f"push {d:+g} on xd at x >= {x:g}" for x, d in self.pushes]
        return ", ".join(parts) or "nominal"

    def to_dict(self):
        return {"beta": self.beta, "force_scale": self.force_scale,
                "angle_scale": self.angle_scale, "apex_noise": list(self.apex_noise),
                "pushes": [list(p) for p in self.pushes], "seed": self.seed}

    @classmethod
    def from_dict(cls, d):
        return cls(beta=d["beta"], force_scale=d["force_scale"], angle_scale=d["angle_scale"],
                   apex_noise=tuple(d["apex_noise"]),
                   pushes=tuple(tuple(p) for p in d["pushes"]), seed=d["seed"])

    def start(self):
        """A fresh execution of this plant: its noise stream and pushes."""
        return PlantRun(self)


class PlantRun:
    """One run's plant: executes steps, draws noise, applies pushes once."""

    def __init__(self, plant):
        self.plant = plant
        self._rng = np.random.default_rng(plant.seed)
        self._pending = list(plant.pushes)

    def executed_control(self, u):
        """The controls the plant applies when ``u`` is commanded."""
        p = self.plant
        return np.array([u[0] * p.angle_scale, u[1] * p.force_scale, u[2] * p.force_scale])

    def execute(self, z, u, terr):
        """The commanded step ``u`` from apex ``z`` as the plant does it.

        Returns
        -------
        result : exact.StepResult
            The plant's step (its foothold and energy are what happened).
            Its ``next_apex`` is before the disturbance below.
        apex : ndarray, shape (3,)
            The next apex the planner measures: the plant's, plus the noise
            and any push due there (NaN if the step failed).
        disturbance : ndarray, shape (2,)
            What noise and pushes added to (xd, y).
        """
        p = self.plant
        res = exact.step(z, self.executed_control(u), terr, beta=p.beta)
        if not res.success:
            return res, res.next_apex, np.zeros(2)
        d = np.zeros(2)
        if p.apex_noise != (0.0, 0.0):
            d += self._rng.normal(0.0, 1.0, 2) * np.array(p.apex_noise)
        apex = res.next_apex.copy()
        while self._pending and apex[0] >= self._pending[0][0]:
            d[0] += self._pending.pop(0)[1]
        apex[1:] += d
        return res, apex, d
