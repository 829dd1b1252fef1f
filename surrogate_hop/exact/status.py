"""Named outcomes of one step of the hopper (docs/model.md, section 5).

A step never raises: it returns one of these integer codes, and every
output of a failed step is NaN. The codes are stable: datasets store them.
"""

OK = 0                  # reached the next apex
NO_TOUCHDOWN = 1        # the foot cannot reach the ground: y_rel <= cos(theta),
                        # the foot starts inside the terrain, or it touches
                        # down moving away from the ground (l' >= 0)
HIP_GROUND = 2          # the hip comes down to the contact height in stance
LEG_COLLAPSE = 3        # the leg shortens below LEG_FLOOR
FELL_BACKWARD = 4       # takeoff with no forward speed
TIMEOUT = 5             # no maximum compression / takeoff within STANCE_TIME_MAX
NO_APEX = 6             # takeoff without upward speed
FOOT_IN_DITCH = 7       # the foot falls past the stone tops into a ditch
TRIP = 8                # the foot strikes the vertical face of a block
BAD_INPUT = 9           # non-finite input, |input| > INPUT_LIMIT, xd <= 0,
                        # |theta| >= pi/2, Pb < 0 or Pt < 0
INTEGRATOR_FAILURE = 10 # step size underflow or too many integrator steps
NO_TAKEOFF = 11         # the leg starts to shorten again before it reaches l = 1

STATUS = {
    OK: "ok",
    NO_TOUCHDOWN: "no_touchdown",
    HIP_GROUND: "hip_ground",
    LEG_COLLAPSE: "leg_collapse",
    FELL_BACKWARD: "fell_backward",
    TIMEOUT: "timeout",
    NO_APEX: "no_apex",
    FOOT_IN_DITCH: "foot_in_ditch",
    TRIP: "trip",
    BAD_INPUT: "bad_input",
    INTEGRATOR_FAILURE: "integrator_failure",
    NO_TAKEOFF: "no_takeoff",
}
"""Code -> name. The names appear in run records and dataset attributes."""

STATUS_CODE = {name: code for code, name in STATUS.items()}

# Physical limits shared by the numba map and the scipy reference.
LEG_FLOOR = 0.2          # leg length below which the step counts as a collapse
STANCE_TIME_MAX = 10.0   # longest compression or restitution phase, in sqrt(l0/g)
BETA = 40.0              # default leg gain k l0 / (m g)
INPUT_LIMIT = 1e6        # largest |value| of an input (apex, height, angle, force) the
                         # map computes; beyond it the row is bad_input: far outside any
                         # hop, and from about 1e140 the integrator's squares overflow
# Ranges of the map's parameters that the API and the command line accept.
BETA_RANGE = (1e-2, 1e5)         # leg gain: measured well behaved across this range
RTOL_RANGE = (2.3e-14, 1e-4)     # below ~100 eps double precision cannot deliver it;
                                 # above 1e-4 the errors reach 1e-3 and statuses change
ATOL_RANGE = (1e-20, 1e-4)       # below ~1e-30 every step underflows (the work
                                 # integrals start at 0)
