"""Internal extraction: a simulated z gyroscope inside the operator's block, integrated to an angle.

Error model of one sample ``k`` (period ``dt = 1 / rate_hz``), all rates in rad/s inside the code:

    measured_k = quantise(clip((1 + s) * omega_k + b_k + n_k, +-range))
    b_k = b_{k-1} + K * sqrt(dt) * N(0, 1)          (bias random walk, "rate random walk")
    n_k = N_d * sqrt(rate_hz) * N(0, 1)             (white noise of density N_d)
    angle += (measured_k - b_hat) * dt             (host-side integration, b_hat from calibrate())

``omega_k`` is the block's true mean rate over the sample period; ``s`` a fixed scale-factor error;
``b_0`` the initial zero-rate offset. Integrating the white noise gives an angle random walk
``N_d * sqrt(t)``; the bias walk gives ``K * t**1.5 / sqrt(3)``; an uncorrected bias ``b`` gives
``b * t``: the drift that grows over time in the paper's Fig. 7a.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from efold_lib.sensors.base import HoldLast, Reading, SensorError, check_time, finite_float

__all__ = ["ImuSpec", "MPU6050", "SimulatedImu"]

DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuSpec:
    """Error model of a z gyroscope; units as in datasheets (degrees), converted to rad inside.

    Defaults: **InvenSense MPU-6050** (product specification PS-MPU-6000A-00, rev. 3.4, gyroscope
    specifications, full-scale range FS_SEL=0), a common consumer 6-axis IMU:

    ================================  ============  ====================================================
    field                             default       source
    ================================  ============  ====================================================
    ``noise_density_dps_rthz``        0.005         rate noise spectral density, deg/s/sqrt(Hz)
    ``zero_rate_offset_dps``          20.0          initial zero-rate-output tolerance, +-deg/s; the
                                                    initial bias is drawn N(0, (tol/3)^2), clipped to tol
    ``scale_tolerance``               0.03          sensitivity scale factor tolerance, +-3 %; the scale
                                                    error is drawn N(0, (tol/3)^2), clipped to tol
    ``lsb_dps``                       1/131         sensitivity 131 LSB/(deg/s): quantisation step, deg/s
    ``range_dps``                     250.0         full-scale range, +-deg/s (saturation)
    ``bias_walk_dps_rts``             0.004         bias random walk, deg/s/sqrt(s): **assumed**, the
                                                    datasheet gives no bias-instability figure; this
                                                    makes a calibrated IMU drift about 1 deg per minute
    ``rate_hz``                       100.0         output data rate, Hz (the part allows 4 Hz - 8 kHz);
                                                    a multiple of the 25 Hz control rate
    ================================  ============  ====================================================

    Example: ``ImuSpec(bias_walk_dps_rts=0.0)`` for a drift-free (calibrated, no-walk) gyro.
    """

    noise_density_dps_rthz: float = 0.005
    zero_rate_offset_dps: float = 20.0
    scale_tolerance: float = 0.03
    lsb_dps: float = 1.0 / 131.0
    range_dps: float = 250.0
    bias_walk_dps_rts: float = 0.004
    rate_hz: float = 100.0

    def __post_init__(self) -> None:
        for name in (
            "noise_density_dps_rthz",
            "zero_rate_offset_dps",
            "scale_tolerance",
            "lsb_dps",
            "bias_walk_dps_rts",
        ):
            v = finite_float(getattr(self, name))
            if v is None or v < 0:
                raise SensorError(f"ImuSpec.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        for name in ("range_dps", "rate_hz"):
            v = finite_float(getattr(self, name))
            if v is None or v <= 0:
                raise SensorError(f"ImuSpec.{name} must be a finite number > 0, got {getattr(self, name)!r}")

    def drift_std(self, t: float | np.ndarray, calibration_s: float | None = 2.0) -> np.ndarray:
        """Predicted standard deviation (rad) of the angle error ``t`` seconds after a rezero, block at rest.

        ``calibration_s``: length (s) of the :meth:`SimulatedImu.calibrate` run just before, or ``None``
        for an uncalibrated gyro (then the initial zero-rate offset dominates). Quantisation is counted as
        extra white noise (``lsb**2 / 12`` per sample). This is the bound the tests check against.
        """
        t = np.asarray(t, dtype=np.float64)
        n2 = (self.noise_density_dps_rthz * DEG) ** 2 + (self.lsb_dps * DEG) ** 2 / 12.0 / self.rate_hz
        k2 = (self.bias_walk_dps_rts * DEG) ** 2
        if calibration_s is None:
            b2 = (self.zero_rate_offset_dps * DEG / 3.0) ** 2
        else:
            tc = float(calibration_s)
            b2 = n2 / tc + k2 * tc / 3.0
        return np.sqrt(n2 * t + k2 * t**3 / 3.0 + b2 * t**2)


MPU6050 = ImuSpec()
"""The default spec: InvenSense MPU-6050 at FS_SEL=0, 100 Hz output (see :class:`ImuSpec`)."""


class SimulatedImu:
    """A z gyroscope inside the operator's block, integrated to the block's angle (a :class:`Sensor`).

    ``read(true_angle, t)`` advances the gyro from the previous read to ``t`` (s): the block's true angle
    (rad) is interpolated linearly between reads, sampled at ``spec.rate_hz``, corrupted as in the module
    docstring and integrated. The reading's angle is the integrated estimate at the last sample at or before
    ``t``; it is always ``valid`` (an IMU never loses its target) unless the input is rejected: a NaN/inf
    angle or time, or a time before the previous read, is counted in ``rejected`` and answered with the
    held value, ``valid=False``. ``extra["rate"]`` is the gyro's last sample minus the bias estimate (rad/s): the
    end effect's rotational speed measured directly, with the gyro's noise, bias and scale error and no delay
    beyond one sample.

    Args:
        spec: error model (:class:`ImuSpec`, default MPU-6050).
        seed: seed of the noise, bias and scale draws (``None``: fresh entropy).
        initial_angle: the estimate at the first read (rad); ``None``: the first read's true angle
            (as if rezeroed on the truth).
        timeout_s: only used for readings after rejected input (``stale`` when the last good one is older).
        source: the readings' ``source``.

    Attributes (simulation truth, for plots): ``bias`` (rad/s, current), ``scale_error`` (-),
    ``bias_estimate`` (rad/s, from :meth:`calibrate`), ``rejected`` (count).
    """

    def __init__(
        self,
        spec: ImuSpec = MPU6050,
        seed: int | None = None,
        initial_angle: float | None = None,
        timeout_s: float = 0.5,
        source: str = "imu",
    ) -> None:
        if not isinstance(spec, ImuSpec):
            raise SensorError(f"spec must be an ImuSpec, got {type(spec).__name__}")
        if initial_angle is not None and finite_float(initial_angle) is None:
            raise SensorError(f"initial_angle must be finite or None, got {initial_angle!r}")
        self.spec = spec
        self.source = source
        self.initial_angle = None if initial_angle is None else float(initial_angle)
        self.rng = np.random.default_rng(seed)
        tol = spec.zero_rate_offset_dps * DEG
        self.bias = float(np.clip(self.rng.normal(0.0, tol / 3.0), -tol, tol)) if tol > 0 else 0.0
        st = spec.scale_tolerance
        self.scale_error = float(np.clip(self.rng.normal(0.0, st / 3.0), -st, st)) if st > 0 else 0.0
        self._dt = 1.0 / spec.rate_hz
        self._sigma = spec.noise_density_dps_rthz * DEG * math.sqrt(spec.rate_hz)
        self._walk = spec.bias_walk_dps_rts * DEG * math.sqrt(self._dt)
        self._lsb = spec.lsb_dps * DEG
        self._range = spec.range_dps * DEG
        self._hold = HoldLast(source, timeout_s)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the integration, the calibration and the counters (the device's bias stays: same part)."""
        self.bias_estimate = 0.0
        self.rejected = 0
        self.samples = 0
        self._estimate: float | None = None
        self._t: float | None = None
        self._true_t: float | None = None  # true angle at the last read
        self._k: int = 0  # index of the last sample taken
        self._true_k = 0.0  # true angle at the last sample
        self._rate = 0.0  # the last gyro sample minus the bias estimate (rad/s)
        self._hold.reset()

    def rezero(self, angle: float = 0.0) -> None:
        """Set the current estimate to ``angle`` (rad): "the block is at ``angle`` now"."""
        a = finite_float(angle)
        if a is None:
            raise SensorError(f"rezero angle must be finite, got {angle!r}")
        self._estimate = a

    def _measure(self, omega: np.ndarray) -> np.ndarray:
        """Gyro output (rad/s, quantised) for true rates ``omega``; advances the bias walk."""
        n = omega.size
        if self._walk > 0:
            walk = self.bias + self._walk * np.cumsum(self.rng.standard_normal(n))
            self.bias = float(walk[-1])
        else:
            walk = np.full(n, self.bias)
        raw = (1.0 + self.scale_error) * omega + walk + self._sigma * self.rng.standard_normal(n)
        raw = np.clip(raw, -self._range, self._range)
        if self._lsb > 0:
            raw = np.round(raw / self._lsb) * self._lsb
        self.samples += n
        return raw

    def calibrate(self, duration_s: float = 2.0) -> float:
        """Estimate the gyro bias with the block held still for ``duration_s`` seconds; returns it (rad/s).

        The block is assumed at rest for that time (the simulated bias keeps walking meanwhile); the
        estimate (mean output) is subtracted from every later sample. The reading clock is not advanced:
        call it before the run, or while the operator holds the block still, then :meth:`rezero`.
        """
        d = finite_float(duration_s)
        if d is None or d <= 0:
            raise SensorError(f"duration_s must be a finite number > 0, got {duration_s!r}")
        n = max(1, int(round(d * self.spec.rate_hz)))
        self.bias_estimate = float(np.mean(self._measure(np.zeros(n))))
        return self.bias_estimate

    # ------------------------------------------------------------------ reading
    def read(self, true_angle: float | None = None, t: float | None = None) -> Reading:
        """Advance to time ``t`` (s) with the block at ``true_angle`` (rad, continuous); see the class doc."""
        if t is None or true_angle is None:
            raise SensorError("SimulatedImu.read needs the block's true angle and the time: read(true_angle, t)")
        tt, why = check_time(t, self._t)
        theta = finite_float(true_angle)
        if tt is None or theta is None:
            self.rejected += 1
            now = tt if tt is not None else (self._t if self._t is not None else 0.0)
            return self._hold.invalid(
                now, why or f"true angle {true_angle!r} is not a finite number", rejected=self.rejected
            )
        k_now = int(math.floor(tt * self.spec.rate_hz + 1e-9))
        if self._t is None:  # first read: start here
            self._estimate = (
                (theta if self.initial_angle is None else self.initial_angle)
                if self._estimate is None
                else self._estimate
            )
            self._k, self._true_k = k_now, theta
        elif k_now > self._k:
            n = k_now - self._k
            if n > 360_000_000 // 100:
                raise SensorError(f"gap of {tt - self._t:.0f} s between reads is too long to simulate")
            s = (self._k + np.arange(1, n + 1)) * self._dt
            span = tt - self._t
            frac = np.clip((s - self._t) / span, 0.0, 1.0) if span > 0 else np.ones(n)
            th = self._true_t + frac * (theta - self._true_t)
            omega = np.diff(th, prepend=self._true_k) / self._dt
            meas = self._measure(omega)
            assert self._estimate is not None
            self._estimate += float(np.sum(meas - self.bias_estimate) * self._dt)
            self._rate = float(meas[-1] - self.bias_estimate)
            self._k, self._true_k = k_now, float(th[-1])
        self._t, self._true_t = tt, theta
        assert self._estimate is not None
        return self._hold.valid(
            self._estimate,
            tt,
            bias_estimate=self.bias_estimate,
            bias=self.bias,
            samples=self.samples,
            rate=self._rate,
        )

    def __repr__(self) -> str:
        return f"SimulatedImu(spec={self.spec!r}, source={self.source!r})"


def ideal_spec(**overrides: Any) -> ImuSpec:
    """An error-free gyro spec (no noise, bias, scale error, quantisation), with ``overrides`` applied."""
    base = replace(
        MPU6050,
        noise_density_dps_rthz=0.0,
        zero_rate_offset_dps=0.0,
        scale_tolerance=0.0,
        lsb_dps=0.0,
        bias_walk_dps_rts=0.0,
    )
    return replace(base, **overrides)
