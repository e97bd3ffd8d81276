"""A quiet position for a ball held at rest by static friction, for the safety filter.

On a plant with friction a ball parked near a wall stays where it is while the beam is inside
the static-friction cone. The EKF does not know that (its model, eq. 2, has no friction): its
position estimate at rest keeps an error of about 1.8 mm std (6.6 mm at its largest in a run) on
the hardware-like plants, and its speed estimate wanders around zero. Behind the filter each time
that estimate crosses the wall, or its speed turns to leaving it (the friction margin's side),
the rows push the beam away: a pulse, which the agent's loop then undoes.

While the ball is at rest its position is a constant, and the measurements are that constant plus
white noise, so their mean is the better estimate: after ``n`` samples its error is the sensor's
standard deviation over ``sqrt(n)`` (0.3 mm after 1 s on the fitted plant). :class:`RestEstimate`
decides from what the filter has (its corrected estimate and the ball measurement that
:meth:`agents.estimate_bound.ErrorBound.measurement_z` recovers from the EKF's update) when the
ball is at rest, and then gives the filter the mean with zero speed:

*Entry.* The beam the ball feels (``theta + offset``) is inside a quarter of the nominal
static-friction cone (``|tan(theta + offset)| <= mu_s / 4``: friction holds a ball at rest there
with a margin of two even where the true ``mu_s`` is half the nominal, as ``robust_hw`` may draw,
and a rolling ball slows down unless the true ``mu_r`` is below a quarter of the nominal
``mu_s``; with the fitted coefficients and ``robust_hw``'s range, ``mu_r >= 0.038`` against
``0.018``) and the servo is still (``|dtheta| <= 0.05 rad/s``) for ``0.5 s``, and the
corrected speed estimate was below ``2 cm/s`` when that began. (Rolling friction does not always
stop such a ball within the half second: on the fitted plant a ball at ``2 cm/s`` takes 0.63 s on
a level beam, longer on a beam tilted along its motion, and longer still where the true ``mu_r``
is half the nominal. A ball still rolling when the
mean is taken is left to the exit test below: at a steady ``2 cm/s`` it has then moved at most
about 6 mm unseen.) The mean starts from the corrected position estimate, weighted as two samples.

*Exit.* The beam leaves the cone or the servo moves, or the measurements say the ball moved: an
exponential average of the residuals ``y_z - mean`` (25 samples) passes 4 of its standard
deviations (``sigma_z(mean) sqrt(alpha / (2 - alpha))``, ``sigma_z`` the sensor's standard
deviation at the mean, :func:`ballbeam_env.sensors.ball_noise_std`, larger towards the servo
end). The filter is then back on the EKF's estimate at once.

What it assumes, and what it is not: the sensor noise is white with the context's standard
deviation, and a beam inside a quarter of the nominal cone holds a ball at rest. Nothing bounds the mean
as :class:`~agents.estimate_bound.ErrorBound` bounds the EKF's error (the filter's guarantee does
not cover Gaussian noise either way: the 1 cm between the wall and the score's bound absorbs it).
A ball that starts to move while the mean is used is seen by the exit test after it has moved a few
millimetres (about ``0.6 s`` at ``5 mm/s`` on the fitted plant), less than the EKF's own error at
rest. It is off where it cannot apply: a frictionless plant (``mu_s = 0``) or a noise-free sensor.

The arithmetic is written once on components (floats for one env, arrays for a batch), like
:mod:`agents.estimate_bound`, and gives the same numbers either way.
"""

from __future__ import annotations

import math

import numpy as np

from ballbeam_env import dynamics
from ballbeam_env.params import HardwareParams
from ballbeam_env.sensors import ball_noise_std

__all__ = ["RestEstimate"]

CONE_SHARE = 0.25  # share of the nominal static-friction cone the beam must stay inside
RATE_STILL = 0.05  # servo rate below which the servo is still, rad/s
ENTRY_TIME = 0.5  # s inside the cone, servo still, before the mean is used
ENTRY_SPEED = 0.02  # the largest corrected speed estimate when the hold began, m/s
PRIOR_WEIGHT = 2.0  # the corrected position estimate's weight in the mean, in samples
MAX_SAMPLES = 1000  # the mean's memory: beyond it, an exponential average of this many samples
EXIT_ALPHA = 1.0 / 25.0  # weight of the newest residual in the exit test's average
EXIT_SIGMAS = 4.0  # the exit test's threshold, in standard deviations of that average


class RestEstimate:
    """The rest detector and mean of the module docstring, for ``n`` envs.

    Parameters
    ----------
    mu_s : float
        The nominal static-friction coefficient.
    theta_offset : float
        The nominal beam offset, rad (the ball feels ``theta + offset``).
    hardware : HardwareParams
        The ball sensor's noise (its standard deviation at each position).
    dt : float
        The control period, s.
    """

    def __init__(self, mu_s: float, theta_offset: float, hardware: HardwareParams, dt: float):
        self.tan_max = CONE_SHARE * float(mu_s)
        self.offset = float(theta_offset)
        self.dt = float(dt)
        self.hardware = hardware
        self.exit = EXIT_SIGMAS * math.sqrt(EXIT_ALPHA / (2.0 - EXIT_ALPHA))  # times sigma_z(mean)
        self.active = self.tan_max > 0.0 and (hardware.z_std > 0.0 or hardware.z_std_servo_end > 0.0)
        self.resize(0)

    def resize(self, n: int) -> None:
        """Memory for ``n`` envs, none at rest."""
        self.n = n
        zero = 0.0 if n == 1 else np.zeros(n)
        self._hold = zero  # time inside the cone with the servo still, s
        self._v0 = zero  # |corrected speed| when the hold began, m/s
        self._on = False if n == 1 else np.zeros(n, dtype=bool)
        self._sum = zero  # the mean's numerator and weight
        self._w = zero
        self._ema = zero  # the exit test's average residual, m

    def step(self, z, dz, th, w, y_z, start):
        """Advance every env by one sample and return ``(z, dz, at_rest)``: the position and speed
        the filter should use (the mean and 0 where at rest, else ``z, dz``) and where the mean is
        used. ``z, dz, th, w`` is the filter's corrected estimate, ``y_z`` the ball measurement,
        ``start`` where an episode starts (floats and a bool for one env, arrays for a batch)."""
        if not self.active:
            return z, dz, (False if self.n == 1 else np.zeros(self.n, dtype=bool))
        ops = dynamics._ScalarOps if self.n == 1 else dynamics._ArrayOps
        beam = th + self.offset
        inside = (abs(ops.sin(beam)) <= self.tan_max * abs(ops.cos(beam))) & (abs(w) <= RATE_STILL)
        if self.n == 1:
            inside = bool(inside) and not start
        else:
            inside = inside & ~np.asarray(start, dtype=bool)
        fresh = self._hold == 0.0
        v0 = ops.where(fresh, abs(dz), self._v0)
        hold = ops.where(inside, self._hold + self.dt, 0.0)
        was_on = self._on & inside
        enter = inside & ops.logical_not(was_on) & (hold >= ENTRY_TIME - 1e-9) & (v0 <= ENTRY_SPEED)
        mean = self._sum / ops.where(self._w > 0.0, self._w, 1.0)
        ema = ops.where(was_on, self._ema + EXIT_ALPHA * (y_z - mean - self._ema), 0.0)
        sigma = ball_noise_std(mean, self.hardware, math.exp if self.n == 1 else np.exp)
        moved = was_on & (abs(ema) > self.exit * sigma)
        stay = was_on & ops.logical_not(moved)
        # The mean: kept and extended where it stays (an exponential average past MAX_SAMPLES),
        # started from the corrected estimate where the ball enters rest, dropped elsewhere.
        full = self._w >= MAX_SAMPLES
        keep = ops.where(full, (MAX_SAMPLES - 1.0) / MAX_SAMPLES, 1.0)
        s = ops.where(stay, self._sum * keep + y_z, ops.where(enter, PRIOR_WEIGHT * z + y_z, 0.0))
        wt = ops.where(stay, self._w * keep + 1.0, ops.where(enter, PRIOR_WEIGHT + 1.0, 0.0))
        on = stay | enter
        self._hold = ops.where(moved, 0.0, hold)  # (a ball seen moving starts a new hold)
        self._v0 = v0
        self._on = on
        self._sum, self._w, self._ema = s, wt, ema
        z_rest = s / ops.where(wt > 0.0, wt, 1.0)
        return ops.where(on, z_rest, z), ops.where(on, 0.0, dz), on
