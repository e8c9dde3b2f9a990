"""Power-law fits of displacement decay with lmfit.

Models, for distance r (µm) from the cell centre and displacement magnitude u (µm):

- power law ``u = A r^-n`` (A, n free; or n fixed, the linear-elastic reference);
- finite domain ``u = A r^-n + B r^n`` (the second term is the image of a bounded matrix).

Two fit methods:

``"log"`` (default)
    least squares on ``ln u``: every point weighs by its relative error, the fit is the
    straight line on the log–log plot, the convention of the field. The published mean decay
    power (0.52) was obtained this way.
``"weighted"``
    least squares on u with weights ``1 / noise_sd``: the maximum-likelihood estimate when
    the noise is additive, Gaussian and of constant SD, as the 0.04 µm measurement noise is.

Standard errors come from lmfit's covariance scaled by the reduced chi-square, so they reflect
the scatter actually seen about the model rather than the nominal noise alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import lmfit
import numpy as np

__all__ = [
    "METHODS",
    "PowerLawFit",
    "FiniteDomainFit",
    "fit_power_law",
    "fit_finite_domain",
    "bootstrap_power",
    "rms_error",
]

METHODS = ("log", "weighted")

# Exponent bounds: wide enough for any physical decay, finite so a degenerate data set cannot
# send the optimiser to overflow.
_N_BOUNDS = (-10.0, 10.0)


@dataclass(frozen=True)
class PowerLawFit:
    """Result of fitting ``u = A r^-n``.

    Attributes
    ----------
    A : float
        Amplitude, µm·µm^n.
    n : float
        Decay power (fixed value when `n_fixed`).
    A_stderr, n_stderr : float
        One-sigma standard errors; NaN when they cannot be estimated (too few points, a
        fixed parameter, or a singular covariance).
    rms : float
        Root-mean-square error of the fit on u, µm.
    n_fixed : bool
        Whether n was held fixed.
    method : str
        ``"log"`` or ``"weighted"``.
    success : bool
        Whether the optimiser reported convergence.
    message : str
        The optimiser's message.
    n_points : int
        Number of points fitted.
    """

    A: float
    n: float
    A_stderr: float
    n_stderr: float
    rms: float
    n_fixed: bool
    method: str
    success: bool
    message: str
    n_points: int

    def __call__(self, r: np.ndarray) -> np.ndarray:
        """The fitted u at distances `r` (µm)."""
        return self.A * np.asarray(r, dtype=np.float64) ** -self.n


@dataclass(frozen=True)
class FiniteDomainFit:
    """Result of fitting ``u = A r^-n + B r^n`` (n >= 0)."""

    A: float
    n: float
    B: float
    A_stderr: float
    n_stderr: float
    B_stderr: float
    rms: float
    method: str
    success: bool
    message: str
    n_points: int

    def __call__(self, r: np.ndarray) -> np.ndarray:
        """The fitted u at distances `r` (µm)."""
        r = np.asarray(r, dtype=np.float64)
        return self.A * r**-self.n + self.B * r**self.n


def rms_error(u: np.ndarray, model: np.ndarray) -> float:
    """Root-mean-square difference of `u` and `model` (same units as u)."""
    d = np.asarray(u, dtype=np.float64) - np.asarray(model, dtype=np.float64)
    return float(np.sqrt(np.mean(d * d)))


def fit_power_law(
    r: np.ndarray,
    u: np.ndarray,
    *,
    method: str = "log",
    noise_sd: float = 0.04,
    n: float | None = None,
) -> PowerLawFit:
    """Fit ``u = A r^-n`` to one decay curve.

    Parameters
    ----------
    r : array_like, shape (k,)
        Distances from the cell centre, µm, all > 0.
    u : array_like, shape (k,)
        Displacement magnitudes, µm (> 0 for ``method="log"``).
    method : {"log", "weighted"}
        Least squares on ln u, or on u weighted by ``1 / noise_sd``.
    noise_sd : float
        Measurement noise SD on u, µm (weights of the ``"weighted"`` method).
    n : float, optional
        Hold the power fixed at this value (the linear-elastic reference fit); only A is fitted.

    Returns
    -------
    PowerLawFit
    """
    r, u = _check_curve(r, u, method, n_params=1 if n is not None else 2)
    params = lmfit.Parameters()
    n0, a0 = _loglog_guess(r, u)
    if n is not None:
        n0 = float(n)
        a0 = float(np.exp(np.mean(np.log(np.clip(u, 1e-300, None)) + n0 * np.log(r))))
    params.add("A", value=a0, min=0.0)
    params.add("n", value=n0, min=_N_BOUNDS[0], max=_N_BOUNDS[1], vary=n is None)
    lnr = np.log(r)

    def model(p):
        return p["A"].value * np.exp(-p["n"].value * lnr)

    result = lmfit.minimize(_residual_function(model, u, method, noise_sd), params)
    p = result.params
    return PowerLawFit(
        A=float(p["A"].value),
        n=float(p["n"].value),
        A_stderr=_stderr(p["A"]),
        n_stderr=_stderr(p["n"]),
        rms=rms_error(u, model(p)),
        n_fixed=n is not None,
        method=method,
        success=bool(result.success),
        message=str(result.message),
        n_points=len(r),
    )


def fit_finite_domain(
    r: np.ndarray,
    u: np.ndarray,
    *,
    method: str = "log",
    noise_sd: float = 0.04,
) -> FiniteDomainFit:
    """Fit the finite-domain form ``u = A r^-n + B r^n`` (n >= 0, B of either sign).

    Parameters and methods as in `fit_power_law`. With three parameters, three points fit
    exactly and leave no error estimate (stderrs NaN).
    """
    r, u = _check_curve(r, u, method, n_params=3)
    start = fit_power_law(r, u, method=method, noise_sd=noise_sd)
    params = lmfit.Parameters()
    params.add("A", value=max(start.A, 1e-12), min=0.0)
    params.add("n", value=float(np.clip(start.n, 1e-3, _N_BOUNDS[1])), min=0.0,
               max=_N_BOUNDS[1])
    params.add("B", value=0.0)

    def model(p):
        rn = r ** p["n"].value
        return p["A"].value / rn + p["B"].value * rn

    result = lmfit.minimize(_residual_function(model, u, method, noise_sd), params)
    p = result.params
    return FiniteDomainFit(
        A=float(p["A"].value),
        n=float(p["n"].value),
        B=float(p["B"].value),
        A_stderr=_stderr(p["A"]),
        n_stderr=_stderr(p["n"]),
        B_stderr=_stderr(p["B"]),
        rms=rms_error(u, model(p)),
        method=method,
        success=bool(result.success),
        message=str(result.message),
        n_points=len(r),
    )


def bootstrap_power(
    r: np.ndarray,
    u: np.ndarray,
    *,
    method: str = "log",
    noise_sd: float = 0.04,
    n_boot: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
) -> tuple[float, float, np.ndarray]:
    """Percentile bootstrap interval of the free power n, resampling points with replacement.

    Resamples with fewer than three distinct distances cannot determine a power and are
    drawn again.

    Returns
    -------
    low, high : float
        The ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of n.
    samples : ndarray, shape (n_boot,)
        The bootstrap values of n.
    """
    r, u = _check_curve(r, u, method, n_params=2)
    if n_boot < 10:
        raise ValueError(f"n_boot must be at least 10, got {n_boot}")
    if len(np.unique(r)) < 3:
        raise ValueError("bootstrap needs at least three distinct distances")
    rng = np.random.default_rng(seed)
    samples = np.empty(n_boot)
    k = len(r)
    i = 0
    while i < n_boot:
        idx = rng.integers(0, k, size=k)
        if len(np.unique(r[idx])) < 3:
            continue
        samples[i] = fit_power_law(r[idx], u[idx], method=method, noise_sd=noise_sd).n
        i += 1
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(samples, [alpha, 1.0 - alpha])
    return float(low), float(high), samples


def _check_curve(r, u, method: str, n_params: int) -> tuple[np.ndarray, np.ndarray]:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    r = np.asarray(r, dtype=np.float64).ravel()
    u = np.asarray(u, dtype=np.float64).ravel()
    if r.shape != u.shape:
        raise ValueError(f"r and u differ in length: {r.size} and {u.size}")
    if r.size < max(3, n_params):
        raise ValueError(f"need at least {max(3, n_params)} points, got {r.size}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(u))):
        raise ValueError("r and u must be finite")
    if np.any(r <= 0):
        raise ValueError("r must be > 0")
    if method == "log" and np.any(u <= 0):
        raise ValueError("the log method needs u > 0")
    return r, u


def _loglog_guess(r: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """(n, A) of the straight line through (ln r, ln u): a starting point for any method."""
    slope, intercept = np.polyfit(np.log(r), np.log(np.clip(u, 1e-12, None)), 1)
    return float(np.clip(-slope, *_N_BOUNDS)), float(np.exp(intercept))


def _residual_function(model, u: np.ndarray, method: str, noise_sd: float):
    if method == "log":
        lnu = np.log(u)

        def residual(p):
            # Clip so a trial step with a non-positive model gives a large, finite residual.
            return np.log(np.clip(model(p), 1e-300, None)) - lnu
    else:
        if not noise_sd > 0:
            raise ValueError(f"noise_sd must be > 0, got {noise_sd}")

        def residual(p):
            return (model(p) - u) / noise_sd
    return residual


def _stderr(param: lmfit.Parameter) -> float:
    err = param.stderr
    if not param.vary or err is None or not np.isfinite(err):
        return float("nan")
    return float(err)
