"""Calibration maths: reference values and invariances (docs/spec.md §4)."""

from __future__ import annotations

import numpy as np
import pytest

from intentgate.intent.calibration import (
    CalibrationConfig,
    bin_index,
    calibration_checks,
    crossfit_ece,
    ece,
    ece_floor,
    evaluate_logits,
    fit_temperature,
    nll,
    reliability_diagram,
    softmax,
)


def _sample(n: int, tau_true: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 3, size=(n, 5))
    p = softmax(z, tau_true)
    y = np.array([rng.choice(5, p=row) for row in p])
    return z, y


def test_nll_reference_values() -> None:
    assert nll(np.zeros((3, 5)), np.array([0, 1, 4])) == pytest.approx(np.log(5))
    z = np.array([[np.log(3.0), 0, 0, 0, 0]])  # p = 3/7 for class 0
    assert nll(z, np.array([0])) == pytest.approx(-np.log(3 / 7))
    assert nll(2 * z, np.array([0]), tau=2.0) == pytest.approx(-np.log(3 / 7))
    with pytest.raises(ValueError):
        nll(z, np.array([0]), tau=0.0)


def test_fitted_tau_recovers_the_generating_temperature() -> None:
    z, y = _sample(4000, 2.0)
    fit = fit_temperature(z, y)
    assert fit.tau == pytest.approx(2.0, rel=0.1)
    assert fit.nll < fit.nll_at_1


@pytest.mark.parametrize("seed", range(8))
def test_temperature_never_raises_nll_on_its_fit_set(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    z = rng.normal(0, rng.uniform(0.1, 10), size=(n, 5))
    y = rng.integers(0, 5, size=n)
    fit = fit_temperature(z, y, refuse_bound=False)  # random logits: the search itself, bounds allowed
    assert fit.tau > 0
    lo, hi = CalibrationConfig().tau_bounds
    assert lo <= fit.tau <= hi or fit.tau == 1.0
    assert fit.nll <= nll(z, y, 1.0) + 1e-12
    assert fit.nll == pytest.approx(nll(z, y, fit.tau))


def test_tau_scales_with_the_logits() -> None:
    z, y = _sample(2000, 1.5, seed=3)
    t1 = fit_temperature(z, y).tau
    t3 = fit_temperature(3 * z, y).tau
    assert t3 == pytest.approx(3 * t1, rel=1e-3)


def test_tau_invariant_to_label_relabelling_and_shift() -> None:
    z, y = _sample(1000, 0.7, seed=5)
    perm = np.array([3, 0, 4, 1, 2])
    inv = np.argsort(perm)
    t = fit_temperature(z, y).tau
    assert fit_temperature(z[:, perm], inv[y]).tau == pytest.approx(t, rel=1e-4)
    assert fit_temperature(z + 7.0, y).tau == pytest.approx(t, rel=1e-4)


def test_separable_overconfident_and_degenerate_cases() -> None:
    from intentgate.intent.calibration import DegenerateFitError

    z = np.array([[10.0, 0, 0, 0, 0]] * 10)
    y = np.zeros(10, dtype=int)  # always right: sharpens to the lower bound → refused
    with pytest.raises(DegenerateFitError, match="lower bound.*accuracy 1.000"):
        fit_temperature(z, y)
    fit = fit_temperature(z, y, refuse_bound=False)
    assert 0 < fit.tau <= 1.0 and fit.nll <= fit.nll_at_1
    rng = np.random.default_rng(0)  # confident logits unrelated to the labels: flattens to the upper bound
    zu, yu = rng.normal(0, 3, (400, 5)), rng.integers(0, 5, 400)
    with pytest.raises(DegenerateFitError, match="upper bound.*accuracy 0.2.*NLL"):
        fit_temperature(zu, yu)
    e = fit_temperature(np.zeros((0, 5)), np.zeros(0, dtype=int))
    assert e.tau == 1.0 and e.n == 0
    with pytest.raises(ValueError):
        fit_temperature(np.full((2, 5), np.nan), np.array([0, 1]))


def test_ece_edges_zero_and_one() -> None:
    assert bin_index(np.array([0.0, 1e-9, 1 / 15, 0.5, 1.0]), 15).tolist() == [0, 0, 0, 7, 14]
    assert ece(np.array([1.0, 1.0, 1.0]), np.array([1, 1, 1])) == 0.0
    assert ece(np.array([1.0]), np.array([0])) == 1.0
    assert ece(np.array([0.0]), np.array([1])) == 1.0
    assert ece(np.array([0.0, 0.0]), np.array([0, 0])) == 0.0
    with pytest.raises(ValueError):
        ece(np.array([1.2]), np.array([1]))
    assert np.isnan(ece(np.array([]), np.array([])))


def test_ece_reference_value() -> None:
    # two bins used: (0.6: 1 of 2 right) and (0.9: 2 of 2 right) → (2·0.1 + 2·0.1) / 4
    c = np.array([0.6, 0.6, 0.9, 0.9])
    ok = np.array([1, 0, 1, 1])
    assert ece(c, ok) == pytest.approx(0.1)


def test_evaluate_logits_confusion_and_per_label(tmp_path) -> None:
    z = np.eye(5)[[0, 1, 1, 3, 4, 4]] * 5
    y = np.array([0, 1, 2, 3, 4, 0])
    m = evaluate_logits(z, y, 1.0)
    assert m.n == 6 and m.accuracy == pytest.approx(4 / 6)
    assert m.confusion[2][1] == 1 and m.confusion[0][4] == 1 and sum(map(sum, m.confusion)) == 6
    assert m.per_label["merge"] == {"n": 1, "accuracy": 0.0}
    assert m.per_label["yield"]["accuracy"] == 0.5
    png = reliability_diagram(z, y, 1.0, tmp_path / "rel.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_ece_floor_is_the_bias_of_a_calibrated_model() -> None:
    # certain and right: no bias; the floor shrinks with n and its p95 sits above its mean
    assert ece_floor(np.ones(50)) == (0.0, 0.0)
    small, _ = ece_floor(np.full(200, 0.7))
    large, p95 = ece_floor(np.full(20000, 0.7))
    assert large < small and p95 >= large
    # a calibrated model sampled by the same rule lands inside the floor's spread
    rng = np.random.default_rng(3)
    c = rng.uniform(0.3, 1.0, 1200)
    measured = ece(c, rng.random(len(c)) < c)
    mean, p95 = ece_floor(c)
    assert 0.0 < mean < 0.06 and measured < p95 + 0.02
    assert ece_floor(c, seed=1) != ece_floor(c, seed=2)  # a Monte Carlo figure, seeded
    with pytest.raises(ValueError, match="draws"):
        ece_floor(c, draws=0)


def test_crossfit_ece_refits_tau_without_the_held_out_scene() -> None:
    rng = np.random.default_rng(0)
    n = 900
    y = rng.integers(0, 5, n)
    z = rng.normal(0.0, 1.0, (n, 5))
    z[np.arange(n), y] += 1.5
    groups = np.array([f"s{i % 3}" for i in range(n)])
    # the same logit scale in every scene: the held-out τ is the pooled one, so ECE barely moves
    pooled = fit_temperature(z, y).tau
    m = evaluate_logits(z, y, pooled)
    assert crossfit_ece(z, y, groups) == pytest.approx(m.ece, abs=0.02)
    # one scene five times as confident as the others: its τ from the other scenes is wrong, ECE grows
    z2 = z.copy()
    z2[groups == "s0"] *= 5.0
    in_sample = evaluate_logits(z2, y, fit_temperature(z2, y).tau).ece
    assert crossfit_ece(z2, y, groups) > in_sample
    checks = calibration_checks(z2, y, 1.0, tuple(groups))
    assert checks["crossfit_groups"] == 3 and checks["ece_crossfit"] == pytest.approx(crossfit_ece(z2, y, groups))
    assert calibration_checks(z2, y, 1.0)["ece_crossfit"] is None  # no scenes: no cross-fit
    with pytest.raises(ValueError, match="two groups"):
        crossfit_ece(z, y, ["a"] * n)
    with pytest.raises(ValueError, match="align"):
        crossfit_ece(z, y, groups[:-1])
