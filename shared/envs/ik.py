"""The peg-in-hole arm's inverse kinematics: one damped least-squares step, compiled.

    dq = J+ e + (I - J+ J) k (q_rest - q),   J+ = J^T (J J^T + lambda^2 I)^-1,   q' = clip(q + dq)

The env calls this once per simulator step (25 times a decision on the fast preset). Written with numpy
it was 14 small-array calls, about 60% of a decision's time (docs/benchmarks.md, env step speed); here it
is one compiled call. J J^T + lambda^2 I is symmetric positive definite, so it is solved by Cholesky,
and J+ = (A^-1 J)^T needs no explicit inverse. tests/unit/envs/test_ik.py checks it against the numpy
formula above.
"""

from __future__ import annotations

import numpy as np

from shared.compiled import jit


@jit
def dls_step(jac, err, q, rest, damping, null_gain, lower, upper):  # pragma: no cover - compiled
    """Joint targets q' (float64[n]) one damped least-squares step from q towards the task-space error
    err (float64[m]: position, then rotation vector), for the m x n Jacobian jac, with the null-space
    pull null_gain * (rest - q), clipped to [lower, upper]."""
    m, n = jac.shape
    # A = J J^T + damping^2 I, lower triangle; then A = L L^T in place.
    a = np.empty((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += jac[i, k] * jac[j, k]
            a[i, j] = s
        a[i, i] += damping * damping
    for j in range(m):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        d = np.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, m):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / d
    # X = A^-1 J (m x n): forward then back substitution, column by column; J+ = X^T.
    x = np.empty((m, n))
    for c in range(n):
        for i in range(m):
            s = jac[i, c]
            for k in range(i):
                s -= a[i, k] * x[k, c]
            x[i, c] = s / a[i, i]
        for i in range(m - 1, -1, -1):
            s = x[i, c]
            for k in range(i + 1, m):
                s -= a[k, i] * x[k, c]
            x[i, c] = s / a[i, i]
    # dq = J+ e + v - J+ (J v), v = null_gain (rest - q): the null-space term without forming I - J+ J.
    v = np.empty(n)
    for c in range(n):
        v[c] = null_gain * (rest[c] - q[c])
    jv = np.empty(m)
    for i in range(m):
        s = 0.0
        for c in range(n):
            s += jac[i, c] * v[c]
        jv[i] = err[i] - s
    out = np.empty(n)
    for c in range(n):
        s = v[c]
        for i in range(m):
            s += x[i, c] * jv[i]
        t = q[c] + s
        out[c] = min(upper[c], max(lower[c], t))
    return out
