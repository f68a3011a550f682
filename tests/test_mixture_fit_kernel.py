"""The compiled mixture fit against a plain numpy EM, its fixed point and its BIC choice.

``GaussianMixture2D.from_particles`` runs its k-means++ seeding and its EM compiled; these tests
hold it to an independent numpy EM written here (to rounding: means 1e-6 m, covariances 1e-9
relative, weights 1e-12), to the EM's fixed point, to the generator's draws of
``Generator.choice`` and to the BIC's choice of the number of components.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gravfg import earth
from gravfg.factors import GaussianMixture2D
from gravfg.factors import mixture as mx

ORIGIN = np.array([math.radians(45.0), math.radians(2.0), 3000.0])


def cloud_ne(rng, means, sigmas, weights, n):
    """``n`` plane points (n, 2), m, from a mixture of axis-aligned Gaussians."""
    comp = rng.choice(len(weights), size=n, p=weights)
    return np.asarray(means)[comp] + rng.standard_normal((n, 2)) * np.asarray(sigmas)[comp]


def to_lla(ne):
    """Positions (lat, lon, h) whose plane coordinates at :data:`ORIGIN` are ``ne``."""
    plane = GaussianMixture2D(np.ones(1), np.zeros((1, 2)), np.eye(2)[None], ORIGIN)
    return earth.ecef_to_lla(plane.to_ecef(ne))


def numpy_em(x, w, means, floor, max_iter, tol=1e-7):
    """Weighted EM written plainly with numpy (matrix inverse, einsum, logaddexp)."""
    k = means.shape[0]
    mu = means.copy()
    d = x - w @ x
    cov = np.repeat(np.diag(w @ d**2 / k**2 + floor)[None], k, axis=0)
    pi = np.full(k, 1.0 / k)
    prev, ll, n_iter = -np.inf, -np.inf, 0
    while n_iter < max_iter:
        n_iter += 1
        diff = x[None] - mu[:, None]
        q = np.einsum("kni,kij,knj->kn", diff, np.linalg.inv(cov), diff)
        logp = (np.log(pi) - np.log(2 * np.pi) - 0.5 * np.log(np.linalg.det(cov)))[:, None] - q / 2
        lse = np.logaddexp.reduce(logp, axis=0)
        ll = float(w @ lse)
        resp = np.exp(logp - lse) * w
        nk = resp.sum(axis=1)
        pi = nk / nk.sum()
        mu = resp @ x / nk[:, None]
        diff = x[None] - mu[:, None]
        cov = np.einsum("kn,kni,knj->kij", resp, diff, diff) / nk[:, None, None]
        cov = cov + floor * np.eye(2)
        if abs(ll - prev) <= tol * max(1.0, abs(ll)):
            break
        prev = ll
    return pi, mu, cov, ll, n_iter


def assert_same_fit(got, want):
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-6)
    scale = np.abs(want[2]).max(axis=(1, 2))[:, None, None]
    np.testing.assert_array_less(np.abs(got[2] - want[2]) / scale, 1e-9)
    assert got[3] == pytest.approx(want[3], rel=1e-12)


@pytest.mark.parametrize("modes", [1, 2])
def test_compiled_em_matches_numpy_em(modes):
    rng = np.random.default_rng(11)
    if modes == 2:
        x = cloud_ne(
            rng, [(-600.0, 100.0), (500.0, -50.0)], [(120, 80), (60, 150)], [0.4, 0.6], 800
        )
    else:
        x = cloud_ne(rng, [(20.0, -30.0)], [(150, 90)], [1.0], 800)
    w = rng.random(800) ** 2  # PF-like unequal weights
    w /= w.sum()
    for k in (1, 2, 3):
        seeds = mx._kmeanspp(x, w, k, np.random.default_rng(k))
        want = numpy_em(x, w, seeds, 1.0, 100)
        got = mx._em(x, w, seeds, 1.0, 100)
        assert_same_fit(got, want)
        # the same stopping decision: the iteration counts agree
        mu, cov, pi = seeds.copy(), np.empty((k, 2, 2)), np.full(k, 1.0 / k)
        _, n_iter = mx._em_kernel(x, w, mu, cov, pi, 1.0, 100, 1e-7, True)
        assert n_iter == want[4]


def test_em_converges_to_its_fixed_point():
    rng = np.random.default_rng(5)
    x = cloud_ne(rng, [(-400.0, 0.0), (400.0, 200.0)], [(100, 60), (80, 120)], [0.3, 0.7], 1000)
    w = np.full(1000, 1e-3)
    floor = 1.0
    pi, mu, cov, _ = mx._em(x, w, mx._kmeanspp(x, w, 2, rng), floor, 10_000, tol=0.0)
    # at convergence the responsibility-weighted moments reproduce the parameters
    diff = x[None] - mu[:, None]
    q = np.einsum("kni,kij,knj->kn", diff, np.linalg.inv(cov), diff)
    logp = (np.log(pi) - 0.5 * np.log(np.linalg.det(cov)))[:, None] - q / 2
    resp = np.exp(logp - np.logaddexp.reduce(logp, axis=0)) * w
    nk = resp.sum(axis=1)
    np.testing.assert_allclose(nk / nk.sum(), pi, rtol=0, atol=1e-12)
    mu_again = resp @ x / nk[:, None]
    np.testing.assert_allclose(mu_again, mu, rtol=0, atol=1e-8)
    diff = x[None] - mu_again[:, None]
    cov_again = np.einsum("kn,kni,knj->kij", resp, diff, diff) / nk[:, None, None]
    np.testing.assert_allclose(cov_again + floor * np.eye(2), cov, rtol=1e-10)


def test_seeds_draw_from_the_generator_as_choice():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 500):
        p = rng.random(n) ** 4
        p /= p.sum()
        a, b = np.random.default_rng(n), np.random.default_rng(n)
        for _ in range(50):
            assert mx._choose(p, a.random()) == b.choice(n, p=p)
        assert a.bit_generator.state == b.bit_generator.state
    # the seeding as k-means++ by Generator.choice, then 10 weighted Lloyd iterations
    x = cloud_ne(rng, [(0.0, 0.0), (900.0, 0.0), (0.0, 900.0)], [(100, 100)] * 3, [1 / 3] * 3, 600)
    w = rng.random(600)
    w /= w.sum()
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    c = [x[b.choice(600, p=w)]]
    d2 = ((x - c[0]) ** 2).sum(axis=1)
    for _ in range(2):
        c.append(x[b.choice(600, p=w * d2 / (w @ d2))])
        d2 = np.minimum(d2, ((x - c[-1]) ** 2).sum(axis=1))
    c = np.array(c)
    for _ in range(10):
        lab = np.argmin(((x[:, None] - c[None]) ** 2).sum(axis=2), axis=1)
        c = np.array([w[lab == j] @ x[lab == j] / w[lab == j].sum() for j in range(3)])
    np.testing.assert_allclose(mx._kmeanspp(x, w, 3, a), c, rtol=0, atol=1e-9)
    assert a.bit_generator.state == b.bit_generator.state


def test_distinct_count_as_numpy_unique_up_to_its_cap():
    rng = np.random.default_rng(8)
    ne = np.repeat(rng.normal(size=(7, 2)) * 100, 30, axis=0)
    ne = np.vstack([ne, [[0.0, 1.0], [-0.0, 1.0], [-1e-9, 1.0], [1.0, 2.0]]])
    rng.shuffle(ne)
    want = np.unique(np.round(ne, 6), axis=0).shape[0]
    assert want == 9
    for cap in (1, 6, 8, 9, 10, 18):
        assert mx._n_distinct(ne, cap) == min(want, cap)


def test_bic_chooses_two_components_for_two_modes_and_one_for_a_gaussian():
    rng = np.random.default_rng(21)
    two = cloud_ne(
        rng, [(-700.0, 0.0), (700.0, 100.0)], [(150, 100), (120, 160)], [0.45, 0.55], 2000
    )
    fit = GaussianMixture2D.from_particles(to_lla(two), np.ones(2000), rng=np.random.default_rng(1),
                                           n_init=1, origin_lla=ORIGIN)  # fmt: skip
    assert fit.k == 2
    order = np.argsort(fit.means_ne[:, 0])
    np.testing.assert_allclose(fit.means_ne[order], [(-700.0, 0.0), (700.0, 100.0)], atol=20.0)
    one = cloud_ne(rng, [(0.0, 0.0)], [(200, 120)], [1.0], 2000)
    w = rng.random(2000)
    fit = GaussianMixture2D.from_particles(to_lla(one), w, rng=np.random.default_rng(1), n_init=1)
    assert fit.k == 1
