"""The compiled fit kernels against the equations they solve, on exact (noise-free) correlations of known systems:
frequency responses and errors, which no change of state basis alters."""

import numpy as np
import pytest

from servoid.core.kernels import fit_members, held_out_errors


def _system(rng, n, n_u, n_y, with_d):
    a = rng.standard_normal((n, n))
    a *= 0.8 / max(abs(np.linalg.eigvals(a)))
    b, c = rng.standard_normal((n, n_u)), rng.standard_normal((n_y, n))
    d = rng.standard_normal((n_y, n_u)) if with_d else np.zeros((n_y, n_u))
    return a, b, c, d


def _r_yr(a, b, c, d, x0, r_ur):
    """``R_yr(i) = C Aⁱ x0 + Σ_{k<i} C A^{i−1−k} B R_ur(k) + D R_ur(i)``, term by term."""
    out = []
    for i in range(len(r_ur)):
        y = c @ np.linalg.matrix_power(a, i) @ x0 + d @ r_ur[i]
        for k in range(i):
            y = y + c @ np.linalg.matrix_power(a, i - 1 - k) @ b @ r_ur[k]
        out.append(y)
    return np.array(out)


def _response(a, b, c, d, z):
    return np.array([c @ np.linalg.solve(zi * np.eye(len(a)) - a, b) + d for zi in z])


@pytest.mark.parametrize("n, n_r, n_u, n_y, with_d", [(1, 1, 1, 1, False), (3, 1, 1, 1, False),
                                                       (3, 2, 2, 2, True), (4, 2, 1, 2, False)])
def test_exact_correlations_give_back_the_system(rng, n, n_r, n_u, n_y, with_d):
    a, b, c, d = _system(rng, n, n_u, n_y, with_d)
    horizon, lags = 6, 30
    gamma = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(horizon)])
    t = rng.standard_normal((n, n))  # the subspace step sees Γ in some basis of its own
    u_svd, sv, _ = np.linalg.svd(gamma @ t)
    sv = np.r_[sv, np.zeros(horizon * n_y - n)]
    x0 = rng.standard_normal((n, n_r))
    r_ur = rng.standard_normal((lags, n_u, n_r))
    r_yr = _r_yr(a, b, c, d, x0, r_ur)
    fit = fit_members(u_svd[None], sv[None], r_ur[None], r_yr[None], n, with_d)
    a_hat, b_hat, c_hat, d_hat, x0_hat, fit_pct, valid = (x[0] for x in fit)
    assert valid
    z = np.exp(1j * np.linspace(0.01, np.pi, 40))
    truth = _response(a, b, c, d, z)
    assert np.abs(_response(a_hat, b_hat, c_hat, d_hat, z) - truth).max() <= 1e-8 * np.abs(truth).max()
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(a_hat)), np.sort_complex(np.linalg.eigvals(a)),
                               atol=1e-9)
    assert fit_pct == pytest.approx(100.0, abs=1e-6)
    # the correlation initial state in the model's basis reproduces the data
    np.testing.assert_allclose(_r_yr(a_hat, b_hat, c_hat, d_hat, x0_hat, r_ur), r_yr, atol=1e-8 * abs(r_yr).max())


def test_held_out_error_is_the_residual_after_the_initial_state_fit(rng):
    n, n_r, n_u, n_y, lags = 3, 2, 1, 2, 25
    a, b, c, d = _system(rng, n, n_u, n_y, True)
    train_ur, held_ur = rng.standard_normal((2, lags, n_u, n_r))
    x0 = rng.standard_normal((n, n_r))  # the same correlation state in both: the true model predicts exactly
    train_yr, held_yr = _r_yr(a, b, c, d, x0, train_ur), _r_yr(a, b, c, d, x0, held_ur)
    wrong = (a * 0.9, b, c, d)  # a model that does not predict exactly
    stack = [np.stack(m) for m in zip((a, b, c, d), wrong)]
    err = held_out_errors(*stack, np.ones(2, bool), *(np.stack([x, x]) for x in (train_ur, train_yr, held_ur, held_yr)))
    assert err[0] <= 1e-18 * np.sum(held_yr ** 2)
    # the second, by the textbook route: x0 by least squares on the training residual, then the held-out error
    aw, bw, cw, dw = wrong
    obs = np.vstack([cw @ np.linalg.matrix_power(aw, i) for i in range(lags)])
    forced = lambda r_ur: _r_yr(aw, bw, cw, dw, np.zeros((n, n_r)), r_ur).reshape(lags * n_y, n_r)  # noqa: E731
    x0 = np.linalg.lstsq(obs, train_yr.reshape(lags * n_y, n_r) - forced(train_ur), rcond=None)[0]
    expected = np.sum((held_yr.reshape(lags * n_y, n_r) - forced(held_ur) - obs @ x0) ** 2)
    assert err[1] == pytest.approx(expected, rel=1e-9)


def test_a_member_with_non_finite_numbers_is_not_valid_and_leaves_the_others_alone(rng):
    n, horizon, lags = 2, 5, 20
    a, b, c, d = _system(rng, n, 1, 1, False)
    gamma = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(horizon)])
    u_svd, sv, _ = np.linalg.svd(gamma)
    sv = np.r_[sv, np.zeros(horizon - n)]
    r_ur = rng.standard_normal((lags, 1, 1))
    r_yr = _r_yr(a, b, c, d, rng.standard_normal((n, 1)), r_ur)
    bad_ur = r_ur.copy()
    bad_ur[3] = np.nan
    fit = fit_members(np.stack([u_svd, u_svd]), np.stack([sv, sv]), np.stack([bad_ur, r_ur]), np.stack([r_yr, r_yr]),
                      n, False)
    assert list(fit[6]) == [False, True]
    assert np.isnan(fit[1][0]).all() and np.isfinite(fit[1][1]).all()
    err = held_out_errors(*fit[:4], fit[6], np.stack([r_ur, r_ur]), np.stack([r_yr, r_yr]), np.stack([r_ur, r_ur]),
                          np.stack([r_yr, r_yr]))
    assert err[0] == np.inf and err[1] < 1e-18 * np.sum(r_yr ** 2)
    # a rank-deficient regressor (R_ur all zero: B cannot be told) is not valid either, without raising
    zero = fit_members(u_svd[None], sv[None], np.zeros((1, lags, 1, 1)), r_yr[None], n, False)
    assert not zero[6][0]
