"""shared/envs/ik.py: the compiled damped least-squares step against the numpy formula it replaces."""

from __future__ import annotations

import numpy as np
import pytest

from shared.envs.ik import dls_step

pytestmark = pytest.mark.unit


def naive(jac, err, q, rest, damping, null_gain, lower, upper):
    m, n = jac.shape
    j_pinv = jac.T @ np.linalg.inv(jac @ jac.T + damping**2 * np.eye(m))
    dq = j_pinv @ err + (np.eye(n) - j_pinv @ jac) @ (null_gain * (rest - q))
    return np.clip(q + dq, lower, upper)


@pytest.mark.parametrize("damping", [1e-3, 0.01, 0.5])
def test_it_matches_the_numpy_formula_on_random_arms(damping):
    rng = np.random.default_rng(7)
    lower, upper = -np.full(7, 2.9), np.full(7, 2.9)
    for _ in range(300):
        jac = rng.normal(size=(6, 7)) * rng.uniform(0.01, 1.0)
        err, q, rest = rng.normal(size=6) * 0.05, rng.uniform(-2, 2, 7), rng.uniform(-2, 2, 7)
        want = naive(jac, err, q, rest, damping, 0.05, lower, upper)
        got = dls_step(jac, err, q, rest, damping, 0.05, lower, upper)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_a_singular_arm_is_still_solved_and_targets_stay_within_the_limits():
    # Two equal rows: J J^T is singular, the damping keeps the solve defined.
    jac = np.zeros((6, 7))
    jac[0, 0] = jac[1, 0] = 1.0
    err, q, rest = np.full(6, 10.0), np.zeros(7), np.ones(7)
    lower, upper = -np.full(7, 0.5), np.full(7, 0.5)
    got = dls_step(jac, err, q, rest, 0.01, 0.05, lower, upper)
    np.testing.assert_allclose(got, naive(jac, err, q, rest, 0.01, 0.05, lower, upper), rtol=1e-6)
    assert np.all(got <= upper) and np.all(got >= lower) and got[0] == 0.5
