"""Temperature calibration and calibration metrics (docs/spec.md §4): τ, NLL, accuracy, ECE, reliability.

τ is fitted by bounded NLL minimisation on the validation split: the search runs over log τ inside
`CalibrationConfig.tau_bounds`, and τ = 1 is kept whenever the optimum is not strictly better on the fit
set, so the fitted τ is never negative and never raises the fit-set NLL above τ = 1.

>>> z = np.array([[4.0, 0, 0, 0, 0], [0, 4.0, 0, 0, 0], [4.0, 0, 0, 0, 0]])
>>> y = np.array([0, 1, 1])
>>> fit = fit_temperature(z, y)
>>> fit.tau > 1.0, fit.nll <= nll(z, y, 1.0)
(True, True)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..types import LABELS


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """Temperature search and ECE binning."""

    tau_bounds: tuple[float, float] = (0.05, 20.0)  # admissible τ, both > 0
    ece_bins: int = 15  # equal-width confidence bins on [0, 1]
    xatol: float = 1e-5  # tolerance on log τ of the bounded scalar search

    def __post_init__(self) -> None:
        lo, hi = self.tau_bounds
        if not (0 < lo < 1 < hi):
            raise ValueError(f"tau_bounds must satisfy 0 < lo < 1 < hi, got {self.tau_bounds}")
        if self.ece_bins < 1:
            raise ValueError("ece_bins must be >= 1")


#: the plausible temperatures of a stored model: `CalibrationConfig.tau_bounds`, the range `fit_temperature`
#: searches; a τ a model file carries outside it (e.g. 1e-300, which turns every logit into ±inf) is refused
TAU_RANGE: tuple[float, float] = CalibrationConfig().tau_bounds


def check_tau(tau: object, where: str) -> float:
    """``tau`` as a float when it is a finite number within `TAU_RANGE`; ValueError naming ``where``.

    >>> check_tau(1.5, "m")
    1.5
    >>> check_tau(1e-300, "m")
    Traceback (most recent call last):
    ...
    ValueError: m: temperature tau 1e-300 outside the plausible range [0.05, 20]; refit or recalibrate it
    """
    lo, hi = TAU_RANGE
    ok = isinstance(tau, (int, float)) and not isinstance(tau, bool) and np.isfinite(tau) and lo <= tau <= hi
    if not ok:
        raise ValueError(f"{where}: temperature tau {tau!r} outside the plausible range [{lo:g}, {hi:g}]; "
                         "refit or recalibrate it")
    return float(tau)  # type: ignore[arg-type]


def log_softmax(z: np.ndarray) -> np.ndarray:
    """Row-wise log-softmax of (n, k) logits, numerically stable."""
    z = np.asarray(z, dtype=np.float64)
    m = z.max(axis=1, keepdims=True)
    return z - m - np.log(np.exp(z - m).sum(axis=1, keepdims=True))


def softmax(z: np.ndarray, tau: float = 1.0) -> np.ndarray:
    """(n, k) probabilities ``softmax(z / tau)``."""
    return np.exp(log_softmax(np.asarray(z, dtype=np.float64) / tau))


def nll(z: np.ndarray, y: np.ndarray, tau: float = 1.0) -> float:
    """Mean negative log-likelihood of labels ``y`` (n,) under ``softmax(z / tau)`` (nats).

    >>> round(nll(np.zeros((2, 5)), np.array([0, 3])), 6) == round(float(np.log(5)), 6)
    True
    """
    if tau <= 0:
        raise ValueError(f"temperature must be positive, got {tau}")
    if len(y) == 0:
        return float("nan")
    lp = log_softmax(np.asarray(z, dtype=np.float64) / tau)
    return float(-lp[np.arange(len(y)), np.asarray(y)].mean())


@dataclass(frozen=True, slots=True)
class TemperatureFit:
    """Result of `fit_temperature`."""

    tau: float  # fitted temperature, > 0
    nll: float  # fit-set NLL at tau (nats)
    nll_at_1: float  # fit-set NLL at tau = 1 (nats)
    n: int  # fit-set size


class DegenerateFitError(ValueError):
    """The NLL-optimal τ lies on a bound: the logits carry no usable confidence; refused, not reported."""


def fit_temperature(z: np.ndarray, y: np.ndarray, cfg: CalibrationConfig | None = None,
                    refuse_bound: bool = True) -> TemperatureFit:
    """Bounded NLL minimisation over log τ; never worse than τ = 1 on ``(z, y)``.

    A τ on (within 0.1 % of) a bound of ``cfg.tau_bounds`` is degenerate: at the upper bound the model
    is near-uniform (an untrained model's ECE looks excellent there), at the lower one (or wherever the
    fit-set NLL reaches 0) the fit set is separable. With ``refuse_bound`` that raises
    `DegenerateFitError` naming accuracy and NLL.

    Args:
        z: (n, 5) logits. y: (n,) int labels.
    """
    from scipy.optimize import minimize_scalar

    cfg = cfg or CalibrationConfig()
    z = np.asarray(z, dtype=np.float64)
    y = np.asarray(y, dtype=np.int64)
    if z.ndim != 2 or len(z) != len(y):
        raise ValueError(f"logits (n, k) and labels (n,) must align, got {z.shape} and {y.shape}")
    base = nll(z, y, 1.0)
    if len(y) == 0 or not np.all(np.isfinite(z)):
        if len(y) and not np.all(np.isfinite(z)):
            raise ValueError("logits contain non-finite values")
        return TemperatureFit(1.0, base, base, 0)
    lo, hi = np.log(cfg.tau_bounds[0]), np.log(cfg.tau_bounds[1])
    res = minimize_scalar(lambda lt: nll(z, y, float(np.exp(lt))), bounds=(lo, hi), method="bounded",
                          options={"xatol": cfg.xatol})
    tau = float(np.exp(res.x))
    best = nll(z, y, tau)
    # the bounded search may stop at a local point or a bound: compare with the ends and with τ = 1
    for cand in (cfg.tau_bounds[0], cfg.tau_bounds[1]):
        v = nll(z, y, cand)
        if v < best:
            tau, best = float(cand), v
    if not best < base:
        tau, best = 1.0, base
    lo_b, hi_b = cfg.tau_bounds
    separable = best <= 1e-9  # NLL ~ 0 on a whole interval of small τ: the search stops anywhere in it
    if refuse_bound and (tau <= lo_b * 1.001 or tau >= hi_b * 0.999 or separable):
        acc = float((z.argmax(axis=1) == y).mean())
        side = "upper" if tau >= hi_b * 0.999 else "lower"
        why = ("the logits are near-uniform (untrained or collapsed model)" if side == "upper"
               else "the fit set is separable (too few or duplicated windows)")
        raise DegenerateFitError(f"temperature fit is degenerate: tau={tau:.4g} lies on the {side} bound of "
                                 f"{cfg.tau_bounds} ({why}); accuracy {acc:.3f}, NLL {best:.4f} at tau, "
                                 f"{base:.4f} at tau=1, n={len(y)}; not calibrated")
    return TemperatureFit(tau, best, base, len(y))


def ece(confidence: np.ndarray, correct: np.ndarray, n_bins: int = 15) -> float:
    """Expected calibration error with ``n_bins`` equal-width bins on [0, 1].

    Bin b covers (b/n, (b+1)/n]; a confidence of exactly 0 falls in the first bin and exactly 1 in the
    last. Values outside [0, 1] raise.

    >>> ece(np.array([1.0, 1.0]), np.array([True, True]))
    0.0
    >>> ece(np.array([0.0, 1.0]), np.array([False, False]))
    0.5
    """
    c = np.asarray(confidence, dtype=np.float64)
    ok = np.asarray(correct, dtype=np.float64)
    if len(c) == 0:
        return float("nan")
    if np.any(~np.isfinite(c)) or c.min() < 0 or c.max() > 1:
        raise ValueError("confidences must lie in [0, 1]")
    b = bin_index(c, n_bins)
    total = 0.0
    for k in range(n_bins):
        sel = b == k
        if sel.any():
            total += sel.sum() * abs(ok[sel].mean() - c[sel].mean())
    return float(total / len(c))


def bin_index(c: np.ndarray, n_bins: int) -> np.ndarray:
    """(n,) bin of each confidence: ``ceil(c·n) − 1`` clipped to [0, n−1] (0 → bin 0, 1 → bin n−1)."""
    return np.clip(np.ceil(np.asarray(c) * n_bins).astype(np.int64) - 1, 0, n_bins - 1)


@dataclass(frozen=True, slots=True)
class Metrics:
    """Calibrated classification metrics on one split."""

    n: int  # windows
    accuracy: float  # MAP accuracy
    ece: float  # expected calibration error of c_t (ece_bins bins)
    nll: float  # mean NLL at tau (nats)
    tau: float  # temperature applied
    per_label: dict[str, dict[str, float]]  # label → {"n": int, "accuracy": float}
    confusion: list[list[int]]  # (5, 5) rows true label, columns predicted, LABELS order

    def to_dict(self) -> dict[str, Any]:
        return {"n": self.n, "accuracy": self.accuracy, "ece": self.ece, "tau": self.tau, "nll": self.nll,
                "per_label": self.per_label, "confusion": self.confusion}


def evaluate_logits(z: np.ndarray, y: np.ndarray, tau: float, cfg: CalibrationConfig | None = None) -> Metrics:
    """Accuracy, per-label accuracy, confusion, ECE and NLL of ``softmax(z / tau)`` against ``y``."""
    cfg = cfg or CalibrationConfig()
    z = np.asarray(z, dtype=np.float64)
    y = np.asarray(y, dtype=np.int64)
    p = softmax(z, tau) if len(z) else np.zeros((0, len(LABELS)))
    pred = p.argmax(axis=1) if len(p) else np.zeros(0, dtype=np.int64)
    conf = p.max(axis=1) if len(p) else np.zeros(0)
    correct = pred == y
    k = len(LABELS)
    confusion = np.zeros((k, k), dtype=np.int64)
    np.add.at(confusion, (y, pred), 1)
    per = {}
    for i, lab in enumerate(LABELS):
        sel = y == i
        per[lab] = {"n": int(sel.sum()), "accuracy": float(correct[sel].mean()) if sel.any() else float("nan")}
    return Metrics(int(len(y)), float(correct.mean()) if len(y) else float("nan"),
                   ece(conf, correct, cfg.ece_bins) if len(y) else float("nan"),
                   nll(z, y, tau), float(tau), per, confusion.tolist())


def ece_floor(confidence: np.ndarray, n_bins: int = 15, draws: int = 200, seed: int = 0) -> tuple[float, float]:
    """``(mean, 95th percentile)`` of the ECE a *perfectly calibrated* model with these confidences shows.

    Each draw makes window i correct with probability c_i (so the model is calibrated by construction)
    and measures `ece`: what remains is the finite-sample bias of binned ECE. A measured ECE near this
    floor cannot be told from perfect calibration on a split of this size; on the 1,178-window val split
    the floor is about 0.025-0.03 (mean), 0.04 (p95).

    >>> ece_floor(np.ones(10))
    (0.0, 0.0)
    >>> m, p95 = ece_floor(np.full(4000, 0.7)); bool(m < 0.02 and p95 >= m)
    True
    """
    c = np.asarray(confidence, dtype=np.float64)
    if len(c) == 0:
        return float("nan"), float("nan")
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    rng = np.random.default_rng(seed)
    vals = np.array([ece(c, rng.random(len(c)) < c, n_bins) for _ in range(draws)])
    return float(vals.mean()), float(np.percentile(vals, 95))


def crossfit_ece(z: np.ndarray, y: np.ndarray, groups: Sequence[str], cfg: CalibrationConfig | None = None) -> float:
    """ECE with τ fitted leave-one-group-out: each group's (scene's) windows are scaled by the τ fitted on
    the other groups, then ECE is taken over all windows.

    The split's own τ is fitted on the windows it is scored on, which flatters ECE; this asks whether
    the calibration carries over to a scene it was not fitted on. A group whose complement gives a
    degenerate fit keeps that bound's τ (the figure then shows it). Needs at least two groups.
    """
    cfg = cfg or CalibrationConfig()
    z = np.asarray(z, dtype=np.float64)
    y = np.asarray(y, dtype=np.int64)
    g = np.asarray(groups)
    if len(g) != len(y) or z.ndim != 2 or len(z) != len(y):
        raise ValueError(f"logits {z.shape}, labels {y.shape} and groups {g.shape} must align")
    names = np.unique(g)
    if len(names) < 2:
        raise ValueError(f"crossfit_ece needs at least two groups, got {len(names)}")
    zt = np.empty_like(z)
    for name in names:
        m = g == name
        zt[m] = z[m] / fit_temperature(z[~m], y[~m], cfg, refuse_bound=False).tau
    p = softmax(zt)
    return ece(p.max(axis=1), p.argmax(axis=1) == y, cfg.ece_bins)


def calibration_checks(z: np.ndarray, y: np.ndarray, tau: float, groups: Sequence[str] = (),
                       cfg: CalibrationConfig | None = None) -> dict[str, Any]:
    """What an ECE figure means on this split: `ece_floor` at ``tau`` and, with groups, `crossfit_ece`.

    Keys ``ece_floor``, ``ece_floor_p95``, ``ece_crossfit`` (None without at least two groups) and
    ``crossfit_groups``.
    """
    cfg = cfg or CalibrationConfig()
    conf = softmax(z, tau).max(axis=1) if len(z) else np.zeros(0)
    mean, p95 = ece_floor(conf, cfg.ece_bins)
    k = len(set(groups))
    xfit = crossfit_ece(z, y, groups, cfg) if k >= 2 and len(groups) == len(y) else None
    return {"ece_floor": mean, "ece_floor_p95": p95, "ece_crossfit": xfit, "crossfit_groups": k}


def reliability_diagram(z: np.ndarray, y: np.ndarray, tau: float, path: str | Path, n_bins: int = 15,
                        title: str = "") -> Path:
    """Write a reliability diagram PNG (accuracy vs confidence per bin, with counts); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = softmax(z, tau)
    conf, correct = p.max(axis=1), p.argmax(axis=1) == np.asarray(y)
    b = bin_index(conf, n_bins)
    centers = (np.arange(n_bins) + 0.5) / n_bins
    acc = np.array([correct[b == k].mean() if (b == k).any() else np.nan for k in range(n_bins)])
    cnt = np.bincount(b, minlength=n_bins)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(4.5, 5.5), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    ax.bar(centers, np.nan_to_num(acc), width=1.0 / n_bins, edgecolor="k", alpha=0.7, label="accuracy")
    ax.plot([0, 1], [0, 1], "r--", lw=1, label="perfect")
    ax.set_ylabel("accuracy")
    ax.set_title(title or f"reliability (τ={tau:.3f}, ECE={ece(conf, correct, n_bins):.3f})")
    ax.legend(loc="upper left")
    ax2.bar(centers, cnt, width=1.0 / n_bins, edgecolor="k", color="gray")
    ax2.set_xlabel("confidence c_t")
    ax2.set_ylabel("windows")
    ax2.set_xlim(0, 1)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
