"""Tracking metrics of the EFOLD paper (section IV.B), pure NumPy and vectorised.

Every function works along the **last axis** (the step axis) of its inputs, so
one call scores one trial ``(steps,)`` or a batch of trials ``(trials, steps)``
of equal length; action arrays carry the actuator axis last,
``(..., steps, 20)``. One step is :data:`DT` = 0.04 s.

Conventions (shared with :mod:`efold_lib.evaluate`):

* **Alignment.** ``angle[t]`` is the block's z angle *after* the action chosen
  for ``goal[t]`` ran (what :func:`efold_lib.evaluate.rollout` records). A
  policy that reaches every goal within its own control step has zero error
  and zero latency.
* **Angles** are in rad. ``angle`` is the block's continuous (unwrapped) angle;
  errors are wrapped to (-pi, pi] before they are squared, so a block that went
  the short way round is not charged 2 pi. The phase uses the unwrapped angle.

Metrics:

====================================  ==============================================  ==================
function                              what                                            unit
====================================  ==============================================  ==================
:func:`wrapped_mse`                   mean of wrap(angle - goal)^2                    rad^2
:func:`dominant_frequency`            goal's strongest non-DC frequency               rad/step
:func:`latency_steps`                 phase(angle) - phase(goal) at that frequency,   steps (< 0: lag)
                                      divided by the frequency
:func:`latency_seconds`               the same times ``DT``                           s
:func:`saturation_pct`                share of commands with ``|a| >= 0.99``          % of actuator-steps
:func:`energy_per_100_steps`          sum over steps and actuators of ``|a|``,        normalised action x step
                                      scaled to 100 steps
:func:`peak_time`                     steps from the step onset to the peak           steps
:func:`settling_time`                 steps from the onset until the response stays   steps
                                      within 5 % of the step size of the goal
:func:`overshoot_pct`                 (peak - goal) / step size x 100                 %
:func:`steady_state_error_pct`        (mean of the last 20 samples - goal) / step     %
                                      size x 100
:func:`count_drops`                   trials in which the block left the palm         count
:func:`drop_rate`                     their share of all trials                       fraction
:func:`stall_mask`                    steps in a stall: for 1 s the goal is > 1 rad   bool per step
                                      from the block, which spans < 0.25 rad
:func:`stall_count`                   separate stalls                                 count
:func:`longest_run`                   longest run of ``True`` steps (optionally only  steps
                                      runs that overlap a second mask)
====================================  ==============================================  ==================

**Step responses.** For :func:`step_metrics` and friends the response is
indexed by time: ``response[..., i]`` is the angle ``i`` steps after the
episode start (``i = 0`` is the angle at reset), and the goal switches from
``initial`` to ``target`` at step ``onset``: the action of step ``onset`` is the
first one chosen for the new goal, its effect is ``response[..., onset + 1]``.
Peak and settling times are counted **in steps from the onset** (the paper's
Table III seems to count the peak time from step 0; add the onset to compare).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from efold_lib.common import DT

__all__ = [
    "DT",
    "bootstrap_mean_ci",
    "SATURATION_LEVEL",
    "SETTLING_BAND",
    "STEADY_STATE_WINDOW",
    "count_drops",
    "drop_rate",
    "dominant_frequency",
    "energy_per_100_steps",
    "latency_seconds",
    "motion_error_split",
    "latency_steps",
    "overshoot_pct",
    "peak_time",
    "phase_difference",
    "saturation_pct",
    "settling_time",
    "stall_count",
    "stall_mask",
    "STALL_GAP",
    "STALL_MIN_STEPS",
    "STALL_STILL",
    "TIPPED_DEG",
    "true_runs",
    "longest_run",
    "step_metrics",
    "steady_state_error_pct",
    "total_energy",
    "tracking_metrics",
    "wrap_angle",
    "wrapped_error",
    "wrapped_mse",
    "wilson_interval",
]

FloatArray = NDArray[np.float64]

SATURATION_LEVEL: float = 0.99
"""An actuator command counts as saturated when ``|a| >= SATURATION_LEVEL`` (actions are normalised to [-1, 1])."""
SETTLING_BAND: float = 0.05
"""Settling band: 5 % of the step size around the final goal."""
STEADY_STATE_WINDOW: int = 20
"""Steps at the end of a step response averaged for the steady-state error."""


# --------------------------------------------------------------------------- helpers
def _f64(x: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        raise ValueError(f"{name} must have a step axis (last axis), got a scalar")
    return a


def _steps(a: FloatArray, name: str, minimum: int = 1) -> int:
    n = a.shape[-1]
    if n < minimum:
        raise ValueError(f"{name} needs at least {minimum} step(s) on its last axis, got {n}")
    return n


def wrap_angle(x: ArrayLike) -> FloatArray:
    """Map angles (rad) to (-pi, pi]."""
    x = np.asarray(x, dtype=np.float64)
    return np.pi - np.mod(np.pi - x, 2.0 * np.pi)


# --------------------------------------------------------------------------- tracking error
def wrapped_error(angle: ArrayLike, goal: ArrayLike) -> FloatArray:
    """``wrap(angle - goal)`` (rad, in (-pi, pi]), elementwise (broadcasts)."""
    return wrap_angle(np.asarray(angle, dtype=np.float64) - np.asarray(goal, dtype=np.float64))


def wrapped_mse(angle: ArrayLike, goal: ArrayLike) -> FloatArray:
    """Mean over the last (step) axis of ``wrap(angle - goal)**2`` (rad^2).

    The paper labels this number "rad"; it is a mean squared angle. Returns an
    array of the leading shape (a 0-d array for one trial).
    """
    e = wrapped_error(angle, goal)
    if e.ndim == 0:
        raise ValueError("wrapped_mse needs a step axis (last axis)")
    _steps(e, "wrapped_mse")
    return np.mean(e * e, axis=-1)


def motion_error_split(
    angle: ArrayLike, reference: ArrayLike, dt: float = DT, speed_threshold: float = 0.2
) -> dict[str, float]:
    """Where a session's squared tracking error comes from: the steps where ``reference`` moves or holds still.

    ``reference`` is the angle tracked (rad; the operator's true angle or the goal), ``angle`` the block's; a step
    is *moving* when the reference's speed (central differences of the unwrapped reference) exceeds
    ``speed_threshold`` rad/s. Returns ``moving_fraction`` (share of the steps), ``mse`` (rad^2, as
    :func:`wrapped_mse`), ``mse_moving`` and ``mse_holding`` (each step class's contribution to ``mse``, so the two
    add up to it) and ``moving_share`` (``mse_moving / mse``; nan when the error is 0).
    """
    a, r = _f64(angle, "angle"), _f64(reference, "reference")
    if a.ndim != 1 or a.shape != r.shape:
        raise ValueError(f"angle and reference must be 1-D of one length, got {a.shape} and {r.shape}")
    n = _steps(r, "motion_error_split", minimum=2)
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(speed_threshold) and speed_threshold >= 0):
        raise ValueError(f"dt must be > 0 and speed_threshold >= 0, got {dt!r}, {speed_threshold!r}")
    e2 = wrapped_error(a, r) ** 2
    moving = np.abs(np.gradient(np.unwrap(r))) / dt > speed_threshold
    total = float(e2.sum())
    mse = total / n
    return {
        "moving_fraction": float(moving.mean()),
        "mse": mse,
        "mse_moving": float(e2[moving].sum()) / n,
        "mse_holding": float(e2[~moving].sum()) / n,
        "moving_share": float(e2[moving].sum()) / total if total > 0 else math.nan,
    }


# --------------------------------------------------------------------------- latency
def dominant_frequency(goal: ArrayLike, pad: int = 16, min_cycles: float = 1.0) -> FloatArray:
    """The goal's dominant angular frequency (rad/step) along the last axis.

    The mean is removed, a Hann window applied and the spectrum zero-padded
    ``pad`` times; the strongest bin at or above ``min_cycles`` cycles per
    record (lower ones are the window's DC lobe) is refined by a parabola
    through the log magnitude of it and its two neighbours. For a sinusoid of
    ``omega`` rad/step over a few periods the estimate is within ~1e-4 of
    ``omega``. A constant goal has no dominant frequency: ``nan``.
    """
    g = _f64(goal, "goal")
    n = _steps(g, "goal", minimum=4)
    x = (g - g.mean(axis=-1, keepdims=True)) * np.hanning(n)
    nfft = int(2 ** math.ceil(math.log2(max(int(pad), 1) * n)))
    mag = np.abs(np.fft.rfft(x, nfft, axis=-1))
    k_min = max(1, int(math.ceil(min_cycles * nfft / n)))
    k = np.argmax(mag[..., k_min:-1], axis=-1) + k_min
    k = np.clip(k, 1, mag.shape[-1] - 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b, c = (np.log(np.take_along_axis(mag, (k + d)[..., None], axis=-1)[..., 0]) for d in (-1, 0, 1))
        denom = a - 2.0 * b + c
        delta = np.where(np.isfinite(denom) & (denom < 0), 0.5 * (a - c) / denom, 0.0)
    delta = np.clip(np.nan_to_num(delta), -0.5, 0.5)
    omega = 2.0 * np.pi * (k + delta) / nfft
    scale = np.maximum(1.0, np.max(np.abs(g), axis=-1))
    flat = np.ptp(g, axis=-1) <= 1e-12 * scale
    return np.where(flat, np.nan, omega)


def _dtft(x: FloatArray, omega: FloatArray) -> NDArray[np.complex128]:
    """Hann-windowed, mean-removed DTFT of ``x`` (..., n) at ``omega`` (...) rad/step."""
    n = x.shape[-1]
    t = np.arange(n, dtype=np.float64)
    xw = (x - x.mean(axis=-1, keepdims=True)) * np.hanning(n)
    om = np.nan_to_num(np.asarray(omega, dtype=np.float64))
    return np.sum(xw * np.exp(-1j * om[..., None] * t), axis=-1)


def phase_difference(angle: ArrayLike, goal: ArrayLike, omega: ArrayLike | None = None) -> FloatArray:
    """Phase of ``angle`` minus phase of ``goal`` (rad, in (-pi, pi]) at ``omega`` rad/step.

    ``omega`` defaults to :func:`dominant_frequency` of the goal. Both signals
    are mean-removed and Hann-windowed before the Fourier transform. ``nan``
    where ``omega`` is ``nan`` (a constant goal).
    """
    y = _f64(angle, "angle")
    g = _f64(goal, "goal")
    y, g = np.broadcast_arrays(y, g)
    _steps(g, "goal", minimum=4)
    om = dominant_frequency(g) if omega is None else np.broadcast_to(np.asarray(omega, dtype=np.float64), g.shape[:-1])
    cross = _dtft(y, om) * np.conj(_dtft(g, om))
    return np.where(np.isnan(om), np.nan, np.angle(cross))


def latency_steps(angle: ArrayLike, goal: ArrayLike, omega: ArrayLike | None = None) -> FloatArray:
    """Latency of ``angle`` behind ``goal`` in steps: phase difference / frequency (negative = lag).

    ``(phase(angle) - phase(goal)) / omega`` at the goal's dominant frequency
    ``omega`` (rad/step; or the one given). A pure delay by ``k`` steps gives
    ``-k``. The phase is wrapped, so lags beyond half a period (``pi / omega``
    steps) alias. ``nan`` for a constant goal.
    """
    g = _f64(goal, "goal")
    om = dominant_frequency(g) if omega is None else np.broadcast_to(np.asarray(omega, dtype=np.float64), g.shape[:-1])
    return phase_difference(angle, g, om) / om


def latency_seconds(angle: ArrayLike, goal: ArrayLike, omega: ArrayLike | None = None, dt: float = DT) -> FloatArray:
    """:func:`latency_steps` in seconds (times ``dt``, 0.04 s per step)."""
    return latency_steps(angle, goal, omega) * dt


# --------------------------------------------------------------------------- actions
def _actions(actions: ArrayLike) -> FloatArray:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim < 2:
        raise ValueError(f"actions must be (..., steps, actuators), got shape {a.shape}")
    if a.shape[-2] < 1:
        raise ValueError("actions need at least one step")
    return a


def saturation_pct(actions: ArrayLike, level: float = SATURATION_LEVEL) -> FloatArray:
    """Percentage of actuator commands at maximum magnitude, ``|a| >= level``, over steps and actuators.

    ``actions`` is ``(..., steps, actuators)`` in the normalised range [-1, 1];
    returns the leading shape, in % (0-100).
    """
    a = _actions(actions)
    return 100.0 * np.mean(np.abs(a) >= level, axis=(-2, -1))


def total_energy(actions: ArrayLike) -> FloatArray:
    """``sum_steps sum_actuators |a|`` (normalised action x step), over the last two axes."""
    return np.sum(np.abs(_actions(actions)), axis=(-2, -1))


def energy_per_100_steps(actions: ArrayLike, per: int = 100) -> FloatArray:
    """:func:`total_energy` scaled to ``per`` steps (the paper's 100-step episode): ``E * per / steps``.

    With 20 actuators the range is 0 (all centred) to 2000 (all at a limit every step).
    """
    a = _actions(actions)
    return total_energy(a) * (float(per) / a.shape[-2])


def tracking_metrics(angle: ArrayLike, goal: ArrayLike, actions: ArrayLike, dt: float = DT) -> dict[str, FloatArray]:
    """All tracking metrics of one (or a batch of equal-length) trial(s) as a dict.

    Keys: ``mse`` (rad^2), ``latency_steps`` (steps, < 0 lag), ``latency_s`` (s),
    ``omega`` (the goal's dominant frequency, rad/step), ``saturation_pct`` (%),
    ``energy_per_100_steps``, ``steps``.
    """
    y, g = np.broadcast_arrays(_f64(angle, "angle"), _f64(goal, "goal"))
    om = dominant_frequency(g) if g.shape[-1] >= 4 else np.full(g.shape[:-1], np.nan)
    lat = latency_steps(y, g, om) if g.shape[-1] >= 4 else om
    return {
        "mse": wrapped_mse(y, g),
        "latency_steps": lat,
        "latency_s": lat * dt,
        "omega": om,
        "saturation_pct": saturation_pct(actions),
        "energy_per_100_steps": energy_per_100_steps(actions),
        "steps": np.asarray(g.shape[-1]),
    }


# --------------------------------------------------------------------------- step response
def _after_onset(response: ArrayLike, onset: int, target: float, initial: float) -> FloatArray:
    """Normalised response after the onset: ``(y - initial) / (target - initial)``, index j = steps since onset."""
    y = _f64(response, "response")
    n = _steps(y, "response")
    onset = int(onset)
    if not 0 <= onset < n - 1:
        raise ValueError(f"onset must lie in [0, {n - 2}] for a response of {n} steps, got {onset}")
    size = float(target) - float(initial)
    if size == 0.0 or not math.isfinite(size):
        raise ValueError(f"the step size target - initial must be finite and non-zero, got {size!r}")
    return (y[..., onset:] - float(initial)) / size


def peak_time(response: ArrayLike, onset: int, target: float = 1.0, initial: float = 0.0) -> NDArray[np.int64]:
    """Steps from the onset to the (first) peak of the response in the step's direction."""
    r = _after_onset(response, onset, target, initial)
    return np.argmax(r, axis=-1)


def overshoot_pct(response: ArrayLike, onset: int, target: float = 1.0, initial: float = 0.0) -> FloatArray:
    """``(peak - target) / (target - initial) * 100`` (%); negative when the response never reaches the goal.

    For the paper's 0 -> 1 rad step this is ``(phi_peak - 1) / 1 * 100 %``.
    """
    r = _after_onset(response, onset, target, initial)
    return (np.max(r, axis=-1) - 1.0) * 100.0


def settling_time(
    response: ArrayLike, onset: int, target: float = 1.0, initial: float = 0.0, band: float = SETTLING_BAND
) -> FloatArray:
    """Steps from the onset after which the response stays within ``band`` x step size of the target.

    The first ``j`` such that ``|y[onset + k] - target| <= band * |target - initial|`` for every
    ``k >= j`` to the end of the record. ``nan`` when the last sample is outside the band (not
    settled within the record).
    """
    r = _after_onset(response, onset, target, initial)
    inside = np.abs(r - 1.0) <= band + 1e-12
    m = r.shape[-1]
    # index of the last sample outside the band (-1 if none)
    rev = np.flip(~inside, axis=-1)
    any_out = rev.any(axis=-1)
    last_out = np.where(any_out, m - 1 - np.argmax(rev, axis=-1), -1)
    t = (last_out + 1).astype(np.float64)
    return np.where(last_out == m - 1, np.nan, t)


def steady_state_error_pct(
    response: ArrayLike, target: float = 1.0, initial: float = 0.0, window: int = STEADY_STATE_WINDOW
) -> FloatArray:
    """``(mean of the last window samples - target) / (target - initial) * 100`` (%).

    For the paper's 0 -> 1 rad step: ``(mean phi over the last 20 steps - 1) * 100 %``.
    """
    y = _f64(response, "response")
    n = _steps(y, "response")
    w = int(window)
    if not 1 <= w <= n:
        raise ValueError(f"window must lie in [1, {n}], got {window}")
    size = float(target) - float(initial)
    if size == 0.0:
        raise ValueError("the step size target - initial must be non-zero")
    return (np.mean(y[..., n - w :], axis=-1) - float(target)) / size * 100.0


def step_metrics(
    response: ArrayLike,
    onset: int,
    target: float = 1.0,
    initial: float = 0.0,
    band: float = SETTLING_BAND,
    window: int = STEADY_STATE_WINDOW,
) -> dict[str, FloatArray]:
    """Peak time, settling time (steps from onset), overshoot and steady-state error (%) as a dict.

    Keys: ``tp_steps``, ``tst_steps`` (``nan`` if not settled), ``settled`` (bool),
    ``overshoot_pct``, ``ess_pct``. See the module docstring for the indexing of ``response``.
    """
    tst = settling_time(response, onset, target, initial, band)
    return {
        "tp_steps": peak_time(response, onset, target, initial),
        "tst_steps": tst,
        "settled": ~np.isnan(tst),
        "overshoot_pct": overshoot_pct(response, onset, target, initial),
        "ess_pct": steady_state_error_pct(response, target, initial, window),
    }


# --------------------------------------------------------------------------- drops
def count_drops(dropped: ArrayLike) -> int:
    """Number of trials whose ``dropped`` flag is set (the block left the palm)."""
    return int(np.count_nonzero(np.asarray(dropped, dtype=bool)))


def drop_rate(dropped: ArrayLike) -> float:
    """Fraction of trials dropped (``nan`` for no trials)."""
    d = np.asarray(dropped, dtype=bool)
    return float(np.mean(d)) if d.size else math.nan


# --------------------------------------------------------------------------- stalls
STALL_GAP: float = 1.0
"""A stall's goal gap (rad): the goal is farther than this from the block at every step of the window."""
STALL_STILL: float = 0.25
"""A stall's stillness (rad): the block's angle spans less than this over the window."""
STALL_MIN_STEPS: int = 25
"""A stall's window (steps; 25 steps = 1 s)."""


def stall_mask(
    angle: ArrayLike,
    goal: ArrayLike,
    gap: float = STALL_GAP,
    still: float = STALL_STILL,
    min_steps: int = STALL_MIN_STEPS,
) -> NDArray[np.bool_]:
    """Which steps lie in a stall: a window of ``min_steps`` steps in which ``|wrap(angle - goal)| > gap`` rad at
    every step while the block's (continuous) ``angle`` spans less than ``still`` rad. The block is held still far
    from a goal it should be turning to. Boolean, the shape of the broadcast inputs; all ``False`` when there are
    fewer than ``min_steps`` steps."""
    a, g = np.broadcast_arrays(_f64(angle, "angle"), _f64(goal, "goal"))
    m = int(min_steps)
    if m < 2 or not (gap > 0 and still > 0):
        raise ValueError(f"stall_mask needs min_steps >= 2 and gap, still > 0, got {min_steps!r}, {gap!r}, {still!r}")
    n = a.shape[-1]
    if n < m:
        return np.zeros(a.shape, dtype=bool)
    far = np.abs(wrapped_error(a, g)) > gap
    win_a = np.lib.stride_tricks.sliding_window_view(a, m, axis=-1)
    starts = np.lib.stride_tricks.sliding_window_view(far, m, axis=-1).all(axis=-1)
    starts &= (win_a.max(axis=-1) - win_a.min(axis=-1)) < still  # (..., n - m + 1): windows that are stalls
    # a step is covered when one of the windows starting in (t - m, t] is a stall
    c = np.concatenate([np.zeros((*a.shape[:-1], 1)), np.cumsum(starts, axis=-1)], axis=-1)
    t = np.arange(n)
    hi = c[..., np.minimum(t, n - m) + 1]
    lo = c[..., np.maximum(t - m + 1, 0)]
    return (hi - lo) > 0


def stall_count(mask: ArrayLike) -> NDArray[np.int64]:
    """Stalls (separate runs of ``True``) along the last axis of a :func:`stall_mask`."""
    s = np.asarray(mask, dtype=bool)
    rises = s[..., 1:] & ~s[..., :-1]
    return (np.count_nonzero(rises, axis=-1) + s[..., 0]).astype(np.int64)


TIPPED_DEG: float = 20.0
"""A block tilted more than this (degrees) from the palm's normal counts as tipped up (the env's ``info["tilt"]``)."""


def true_runs(mask: ArrayLike) -> list[tuple[int, int]]:
    """The runs of consecutive ``True`` steps of a 1-D ``mask``: ``(start, end)`` pairs, ``end`` exclusive, in
    order."""
    m = np.asarray(mask, dtype=bool).ravel()
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def longest_run(mask: ArrayLike, overlapping: ArrayLike | None = None) -> int:
    """The longest run of consecutive ``True`` steps of a 1-D ``mask`` (steps; 0 for none). With ``overlapping`` (a
    mask of the same length), only the runs that share at least one step with it count."""
    m = np.asarray(mask, dtype=bool).ravel()
    if overlapping is not None:
        o = np.asarray(overlapping, dtype=bool).ravel()
        if o.shape != m.shape:
            raise ValueError(f"longest_run: masks of {m.size} and {o.size} steps")
    best = 0
    for start, end in true_runs(m):
        if overlapping is None or o[start:end].any():
            best = max(best, end - start)
    return best


# --------------------------------------------------------------------------- uncertainty of a mean over tests
def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of a proportion ``successes / trials`` (``(nan, nan)`` for no
    trials): a share of sessions with an event, where the normal approximation fails near 0 and 1."""
    k, n = int(successes), int(trials)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= trials, got {successes!r} of {trials!r}")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if n == 0:
        return math.nan, math.nan
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + float(level) / 2.0)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else mid - half), (1.0 if k == n else mid + half)


def bootstrap_mean_ci(
    values: ArrayLike, level: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval ``(low, high)`` of the mean of ``values`` (any unit).

    Per-test tracking errors are skewed (a few bad sessions dominate the mean), so the interval is resampled
    rather than taken from a normal approximation. Paired differences (the same seeds with two settings) give
    the interval of the change. ``resamples`` resamples with a fixed ``seed``, so a table renders the same
    numbers every time. Non-finite values are an error; fewer than 2 values give ``(nan, nan)``.
    """
    a = _f64(values, "values").ravel()
    if not np.all(np.isfinite(a)):
        raise ValueError("values must be finite")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if int(resamples) < 100:
        raise ValueError(f"resamples must be >= 100, got {resamples!r}")
    if a.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, a.size, size=(int(resamples), a.size))].mean(axis=1)
    tail = (1.0 - float(level)) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return float(low), float(high)
