"""The REML search's inner evaluation (solver._GLS.reml_at) against the dense formula.

The restricted log-likelihood of r ~ N(Jβ, V), V = diag(σ²) + blockdiag(U_k Σ U_kᵀ) with
var_s profiled out is, up to a constant,
    l = −½ [(n − p) log(rᵀ P r) + log det V + log det(Jᵀ V⁻¹ J)],  P = V⁻¹ − V⁻¹J(JᵀV⁻¹J)⁻¹JᵀV⁻¹,
and var_s* = rᵀ P r / (n − p). Computed here with the full N × N matrices (numpy), an
independent route from the Woodbury blocks the solver uses.
"""

import numpy as np
import pytest

from zenith_astrometry.solver import _GLS


def _problem(seed, n_frames=5, per_frame=30, p=7):
    rng = np.random.default_rng(seed)
    n = n_frames * per_frame
    jmat = rng.normal(size=(n, 2, p))
    umat = rng.normal(size=(n, 2, 2)) * 0.3 + np.eye(2)
    r = rng.normal(size=(n, 2))
    sigma = rng.uniform(0.5, 2.0, n)
    active = rng.uniform(size=n) > 0.1
    fidx = np.repeat(np.arange(n_frames), per_frame)
    starts = np.arange(0, n, per_frame)
    return jmat, umat, r, sigma, active, fidx, starts


def _dense(jmat, umat, r, sigma, active, fidx, var_f):
    keep = np.repeat(active, 2)
    n = len(sigma)
    v = np.diag(np.repeat(sigma**2, 2))
    for k in np.unique(fidx):
        rows = np.nonzero(fidx == k)[0]
        u = np.zeros((2 * n, 2))
        for i in rows:
            u[2 * i:2 * i + 2] = umat[i]
        v += u @ np.diag(var_f) @ u.T
    j = jmat.reshape(2 * n, -1)[keep]
    y = r.reshape(-1)[keep]
    v = v[np.ix_(keep, keep)]
    vi = np.linalg.inv(v)
    nrm = j.T @ vi @ j
    pm = vi - vi @ j @ np.linalg.solve(nrm, j.T @ vi)
    ypy = float(y @ pm @ y)
    dof = len(y) - j.shape[1]
    ll = -0.5 * (dof * np.log(ypy) + np.linalg.slogdet(v)[1] + np.linalg.slogdet(nrm)[1])
    return ll, ypy / dof


@pytest.mark.parametrize("var_f", [(0.0, 0.0), (0.4, 0.4), (0.1, 2.5), (0.0, 1.3), (3.0, 0.0)])
@pytest.mark.parametrize("seed", [1, 2])
def test_reml_at_is_the_dense_restricted_likelihood(seed, var_f):
    args = _problem(seed)
    gls = _GLS(*args, 1.0, 0.0)
    ll, vs = gls.reml_at(np.array(var_f))
    ll_d, vs_d = _dense(*args[:5], args[5], np.array(var_f))
    assert vs == pytest.approx(vs_d, rel=1e-9)
    # the constant left out is the same (½ log det of the inactive stars' σ² aside: both
    # routes drop it), so the values themselves agree, not only their differences
    assert ll == pytest.approx(ll_d, rel=1e-9, abs=1e-7)
    # and the stateful route of the solve (set_var, restricted_loglik) gives the same
    gls.set_var(1.0, np.array(var_f))
    ll_s, vs_s = gls.restricted_loglik()
    assert ll_s == pytest.approx(ll, rel=1e-12, abs=1e-9)
    assert vs_s == pytest.approx(vs, rel=1e-12)


def test_reml_at_takes_one_shared_component():
    args = _problem(3)
    gls = _GLS(*args, 1.0, 0.0)
    assert gls.reml_at(0.7) == pytest.approx(gls.reml_at(np.array([0.7, 0.7])), rel=1e-14)
    # the state of the solve is untouched by the search's evaluations
    n0 = gls.n.copy()
    gls.reml_at(np.array([0.2, 5.0]))
    assert np.array_equal(gls.n, n0)
