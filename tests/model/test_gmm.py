"""JointGMM: EM, stream weights, marginal posteriors, the conditional of Eq. 8-10, degenerate input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from avlips.errors import InputShapeError, ModelFormatError, TrainingError
from avlips.model.gmm import JointGMM
from avlips.streams import STATIC_DELTA, JointLayout, StreamSpec, default_streams

# A small layout with the paper's three streams: 2 + 1 + 2 statics, each with a delta (dims 4, 2, 4).
LAYOUT = JointLayout(
    (StreamSpec("mfcc", 2, STATIC_DELTA), StreamSpec("au", 1, STATIC_DELTA), StreamSpec("lips", 2, STATIC_DELTA))
)
D = LAYOUT.dim


def _known_gmm(rng: np.random.Generator, M: int = 3, n: int = 6000) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Frames drawn from a diagonal GMM with well separated components, and its parameters."""
    weights = np.array([0.5, 0.3, 0.2])[:M]
    weights = weights / weights.sum()
    means = rng.normal(scale=6.0, size=(M, D))
    var = rng.uniform(0.3, 2.0, size=(M, D))
    labels = rng.choice(M, size=n, p=weights)
    X = means[labels] + rng.normal(size=(n, D)) * np.sqrt(var[labels])
    return X, {"weights": weights, "means": means, "var": var}


def _correlated_data(rng: np.random.Generator, n: int = 3000, M: int = 3) -> np.ndarray:
    parts = []
    for _ in range(M):
        A = rng.normal(size=(D, D))
        parts.append(rng.normal(size=(n // M, D)) @ A + rng.normal(scale=5.0, size=D))
    return np.concatenate(parts)


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
@pytest.mark.parametrize("stream_weights", [None, {"mfcc": 0.3, "au": 2.0}])
def test_em_never_lowers_the_log_likelihood(covariance_type: str, stream_weights: dict[str, float] | None) -> None:
    rng = np.random.default_rng(1)
    X = _correlated_data(rng)
    calls: list[tuple[int, float]] = []
    g = JointGMM(
        4, layout=LAYOUT, covariance_type=covariance_type, stream_weights=stream_weights, max_iter=30, tol=0.0
    ).fit(X, callback=lambda i, ll: calls.append((i, ll)))
    hist = np.array(g.log_likelihood_history_)
    assert len(hist) == 30 and g.n_iter_ == 30
    assert np.all(np.diff(hist) >= -1e-9 * np.abs(hist[1:]))
    assert hist[-1] > hist[0]  # it did improve
    assert calls == list(enumerate(g.log_likelihood_history_, start=1))
    # The last history entry is the objective of the final parameters.
    if stream_weights is None:
        assert g.score(X) == pytest.approx(hist[-1], rel=1e-10)


def test_recovers_a_known_gmm_up_to_order() -> None:
    rng = np.random.default_rng(2)
    X, truth = _known_gmm(rng)
    g = JointGMM(3, layout=LAYOUT, n_init=2, random_state=0, max_iter=200, tol=1e-8).fit(X)
    cost = ((g.means_[:, None, :] - truth["means"][None]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(cost)
    np.testing.assert_allclose(g.means_[rows], truth["means"][cols], atol=0.15)
    np.testing.assert_allclose(g.weights_[rows], truth["weights"][cols], atol=0.03)
    np.testing.assert_allclose(g.covariances_[rows], truth["var"][cols], rtol=0.2)
    assert g.converged_


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
def test_matches_sklearn_from_the_same_start(covariance_type: str) -> None:
    rng = np.random.default_rng(3)
    X = _correlated_data(rng, n=2400)
    M = 5
    start = JointGMM(M, layout=LAYOUT, covariance_type=covariance_type, max_iter=2, random_state=4).fit(X)
    if covariance_type == "diag":
        prec = 1.0 / start.covariances_
    else:
        prec = np.linalg.inv(start.covariances_)
    init = {"weights_init": start.weights_, "means_init": start.means_, "precisions_init": prec}
    n_iter = 6
    ours = JointGMM(
        M, layout=LAYOUT, covariance_type=covariance_type, max_iter=n_iter, tol=0.0, reg_covar=1e-12, **init
    ).fit(X)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ref = GaussianMixture(M, covariance_type=covariance_type, max_iter=n_iter, tol=0.0, reg_covar=0.0, **init).fit(
            X
        )
    assert ours.log_likelihood_history_[-1] == pytest.approx(ref.score(X), rel=1e-6)
    np.testing.assert_allclose(ours.means_, ref.means_, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(ours.weights_, ref.weights_, rtol=1e-6)
    # Same start, different iteration counts: really different parameters (the check above is not vacuous).
    assert abs(start.score(X) - ref.score(X)) > 1e-6


def _sub_model(g: JointGMM, streams: tuple[str, ...]) -> JointGMM:
    """The GMM of just the columns of ``streams``, built by hand from the joint one."""
    cols = LAYOUT.indices(streams)
    sub_layout = JointLayout(tuple(s for s in LAYOUT.streams if s.name in streams))
    covs = g.covariances_[:, cols] if g.covariance_type == "diag" else g.covariances_[:, cols][:, :, cols]
    arrays = {
        "weights": g.weights_,
        "means": g.means_[:, cols],
        "covariances": covs,
        "stream_weights": np.ones(len(streams)),
    }
    return JointGMM.from_arrays(arrays, layout=sub_layout)


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
@pytest.mark.parametrize("streams", [("mfcc",), ("au",), ("mfcc", "au")])
def test_marginal_posteriors_equal_a_gmm_of_those_columns(covariance_type: str, streams: tuple[str, ...]) -> None:
    rng = np.random.default_rng(5)
    X = _correlated_data(rng)
    g = JointGMM(4, layout=LAYOUT, covariance_type=covariance_type, max_iter=15).fit(X)
    Xs = X[:200, LAYOUT.indices(streams)]
    sub = _sub_model(g, streams)
    post = g.predict_proba(Xs, streams=streams)
    np.testing.assert_allclose(post, sub.predict_proba(Xs, streams=sub.layout.names), atol=1e-10)
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    # The same posteriors from scikit-learn's own formula on those columns.
    ref = GaussianMixture(4, covariance_type=covariance_type)
    ref.weights_, ref.means_, ref.covariances_ = sub.weights_, sub.means_, sub.covariances_
    chol = np.linalg.cholesky(np.linalg.inv(sub.covariances_)) if covariance_type == "full" else None
    ref.precisions_cholesky_ = chol if chol is not None else 1.0 / np.sqrt(sub.covariances_)
    np.testing.assert_allclose(post, ref.predict_proba(Xs), atol=1e-8)
    np.testing.assert_array_equal(g.predict(Xs, streams=streams), post.argmax(axis=1))


def test_stream_weights_scale_each_streams_log_likelihood() -> None:
    rng = np.random.default_rng(6)
    X = _correlated_data(rng)
    g = JointGMM(3, layout=LAYOUT, max_iter=10).fit(X)
    streams = ("mfcc", "au")
    Xs = X[:50, LAYOUT.indices(streams)]
    wm, wa = 0.4, 1.7
    lm = g.weighted_log_prob(X[:50, LAYOUT.slice("mfcc")], ("mfcc",)) - np.log(g.weights_)
    la = g.weighted_log_prob(X[:50, LAYOUT.slice("au")], ("au",)) - np.log(g.weights_)
    expect = np.log(g.weights_) + wm * lm + wa * la
    got = g.weighted_log_prob(Xs, streams, stream_weights={"mfcc": wm, "au": wa})
    np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-9)
    # Weight 0: that stream's values do not matter at all.
    Xs2 = Xs.copy()
    Xs2[:, :4] = rng.normal(size=(50, 4)) * 100
    w0 = {"mfcc": 0.0}
    np.testing.assert_allclose(g.predict_proba(Xs, streams, w0), g.predict_proba(Xs2, streams, w0), atol=1e-12)


@pytest.mark.parametrize("streams", [("mfcc",), ("au",), ("mfcc", "au"), ("au", "mfcc")])
def test_diag_coefficients_give_the_weighted_log_prob(streams: tuple[str, ...]) -> None:
    rng = np.random.default_rng(12)
    X = _correlated_data(rng)
    g = JointGMM(3, layout=LAYOUT, stream_weights={"au": 1.5}, max_iter=10).fit(X)
    order = tuple(n for n in LAYOUT.names if n in streams)
    Xs = X[:60, LAYOUT.indices(order)]
    for weights in (None, {"mfcc": 0.3, "au": 2.0}):
        A_sq, A_lin, c = g.diag_log_prob_coefficients(streams, weights)
        assert A_sq.shape == A_lin.shape == (Xs.shape[1], 3) and c.shape == (3,)
        got = (Xs * Xs) @ A_sq + Xs @ A_lin + c
        np.testing.assert_allclose(got, g.weighted_log_prob(Xs, streams, weights), rtol=1e-10, atol=1e-9)
    full = JointGMM(2, layout=LAYOUT, covariance_type="full", max_iter=3).fit(X)
    with pytest.raises(ModelFormatError, match="diagonal"):
        full.diag_log_prob_coefficients(streams)


def test_full_block_weights_use_each_streams_marginal() -> None:
    rng = np.random.default_rng(7)
    X = _correlated_data(rng)
    g = JointGMM(3, layout=LAYOUT, covariance_type="full", max_iter=10).fit(X)
    w = {"mfcc": 0.5, "au": 2.0}
    got = g.weighted_log_prob(X[:40, :6], ("mfcc", "au"), stream_weights=w)
    parts = [g.weighted_log_prob(X[:40, LAYOUT.slice(s)], (s,)) - np.log(g.weights_) for s in ("mfcc", "au")]
    np.testing.assert_allclose(got, np.log(g.weights_) + 0.5 * parts[0] + 2.0 * parts[1], rtol=1e-10, atol=1e-9)
    # Equal weights: the joint density with the cross-stream covariance, which differs from the block product.
    joint = g.weighted_log_prob(X[:40, :6], ("mfcc", "au"))
    assert not np.allclose(joint, np.log(g.weights_) + parts[0] + parts[1])


def test_conditional_full_against_dense_precision_formula() -> None:
    rng = np.random.default_rng(8)
    X = _correlated_data(rng)
    g = JointGMM(3, layout=LAYOUT, covariance_type="full", max_iter=10).fit(X)
    streams = ("mfcc", "au")
    xcols, ycols = LAYOUT.indices(streams), LAYOUT.indices(("lips",))
    Xs = X[:30, xcols]
    E, Dc = g.conditional(Xs, streams, target="lips")
    assert E.shape == (30, 3, 4) and Dc.shape == (3, 4, 4)
    for m in range(3):
        # Through the joint precision matrix: D = inv(L_YY), E = mu_Y - inv(L_YY) L_YX (x - mu_X).
        lam = np.linalg.inv(g.covariances_[m])
        lyy, lyx = lam[np.ix_(ycols, ycols)], lam[np.ix_(ycols, xcols)]
        d_ref = np.linalg.inv(lyy)
        e_ref = g.means_[m, ycols] - (Xs - g.means_[m, xcols]) @ (d_ref @ lyx).T
        np.testing.assert_allclose(Dc[m], d_ref, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(E[:, m], e_ref, rtol=1e-8, atol=1e-8)
        assert np.all(np.linalg.eigvalsh(Dc[m]) > 0)
    # Observing fewer streams leaves more uncertainty (Schur complement of a smaller block).
    _, D1 = g.conditional(X[:5, LAYOUT.slice("mfcc")], ("mfcc",))
    assert np.all(np.linalg.eigvalsh(D1 - Dc) > -1e-10)


def test_conditional_diag_is_eq10() -> None:
    rng = np.random.default_rng(9)
    X = _correlated_data(rng)
    g = JointGMM(3, layout=LAYOUT, max_iter=5).fit(X)
    E, Dc = g.conditional(X[:7, LAYOUT.slice("au")], ("au",))
    ycols = LAYOUT.indices(("lips",))
    np.testing.assert_array_equal(E, np.broadcast_to(g.means_[:, ycols], (7, 3, 4)))
    np.testing.assert_array_equal(Dc, g.covariances_[:, ycols])
    with pytest.raises(InputShapeError, match="target"):
        g.conditional(X[:7, LAYOUT.slice("lips")], ("lips",))


def test_degenerate_inputs_raise_clear_errors() -> None:
    rng = np.random.default_rng(10)
    g = JointGMM(8, layout=LAYOUT)
    with pytest.raises(TrainingError, match="empty"):
        g.fit(np.zeros((0, D)))
    with pytest.raises(TrainingError, match="fewer than the 8"):
        g.fit(rng.normal(size=(5, D)))
    bad = rng.normal(size=(100, D))
    bad[3, 2] = np.nan
    with pytest.raises(InputShapeError, match="NaN"):
        g.fit(bad)
    bad[3, 2] = np.inf
    with pytest.raises(InputShapeError, match="NaN or infinite"):
        g.fit(bad)
    with pytest.raises(InputShapeError, match=f"\\(T, {D}\\)"):
        g.fit(rng.normal(size=(100, D + 1)))
    with pytest.raises(TrainingError, match="not fitted"):
        g.predict_proba(np.zeros((3, 4)))


@pytest.mark.parametrize("covariance_type", ["diag", "full"])
def test_constant_dimensions_are_floored_not_nan(covariance_type: str) -> None:
    rng = np.random.default_rng(11)
    X = _correlated_data(rng, n=600)
    X[:, 4:6] = 3.0  # the au stream never moves
    X[:, 0] = 0.0
    g = JointGMM(4, layout=LAYOUT, covariance_type=covariance_type, max_iter=20).fit(X)
    assert np.all(np.isfinite(g.log_likelihood_history_))
    post = g.predict_proba(X[:, LAYOUT.slice("au")], ("au",))
    assert np.all(np.isfinite(post))
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert np.all(np.isfinite(g.score_samples(X)))


def test_same_seed_same_model_and_to_from_arrays() -> None:
    rng = np.random.default_rng(12)
    X = _correlated_data(rng)
    a = JointGMM(4, layout=LAYOUT, random_state=3, max_iter=10).fit(X)
    b = JointGMM(4, layout=LAYOUT, random_state=3, max_iter=10).fit(X)
    np.testing.assert_array_equal(a.means_, b.means_)
    c = JointGMM.from_arrays(a.to_arrays(), layout=LAYOUT)
    np.testing.assert_array_equal(c.predict_proba(X[:, :4]), a.predict_proba(X[:, :4]))
    assert c.log_likelihood_history_ == a.log_likelihood_history_
    arrays = a.to_arrays()
    arrays["means"] = arrays["means"][:, :-1]
    with pytest.raises(ModelFormatError, match="means"):
        JointGMM.from_arrays(arrays, layout=LAYOUT)
    arrays = a.to_arrays()
    arrays["covariances"] = -arrays["covariances"]
    with pytest.raises(ModelFormatError, match="positive"):
        JointGMM.from_arrays(arrays, layout=LAYOUT)
    arrays = a.to_arrays()
    arrays["weights"] = arrays["weights"] * 2
    with pytest.raises(ModelFormatError, match="sum to 1"):
        JointGMM.from_arrays(arrays, layout=LAYOUT)


def test_paper_layout_shapes() -> None:
    layout = JointLayout(default_streams())
    rng = np.random.default_rng(13)
    X = rng.normal(size=(500, layout.dim))
    g = JointGMM(4, layout=layout, max_iter=3).fit(X)
    assert g.means_.shape == (4, 91) and g.covariances_.shape == (4, 91)
    post = g.predict_proba(X[:, :51], ("mfcc", "au"))
    assert post.shape == (500, 4)
    E, Dc = g.conditional(X[:, :39], ("mfcc",))
    assert E.shape == (500, 4, 40) and Dc.shape == (4, 40)


def test_threads_do_not_change_the_result() -> None:
    rng = np.random.default_rng(14)
    X = _correlated_data(rng, n=9000)
    fits = [JointGMM(4, layout=LAYOUT, max_iter=8, tol=0.0, chunk_size=1000, n_jobs=j).fit(X) for j in (1, 3)]
    np.testing.assert_array_equal(fits[0].means_, fits[1].means_)
    np.testing.assert_array_equal(fits[0].covariances_, fits[1].covariances_)
    assert fits[0].log_likelihood_history_ == fits[1].log_likelihood_history_


def test_sparse_m_step_equals_the_dense_one(monkeypatch: pytest.MonkeyPatch) -> None:
    import avlips.model.gmm as gmm_module
    import avlips.model.kernels as kernels_module

    rng = np.random.default_rng(15)
    centres = rng.normal(scale=8.0, size=(16, D))
    X = centres[rng.integers(0, 16, size=6000)] + rng.normal(size=(6000, D))
    calls = []
    kernel = kernels_module.sparse_moments

    def counting(*args: np.ndarray) -> None:
        calls.append(1)
        kernel(*args)

    monkeypatch.setattr(kernels_module, "sparse_moments", counting)
    sparse = JointGMM(16, layout=LAYOUT, max_iter=10, tol=0.0, random_state=1).fit(X)
    assert calls  # the posteriors of separated components are peaked: the sparse kernel ran
    monkeypatch.setattr(gmm_module, "_SPARSE_FRACTION", -1.0)
    dense = JointGMM(16, layout=LAYOUT, max_iter=10, tol=0.0, random_state=1).fit(X)
    np.testing.assert_allclose(sparse.means_, dense.means_, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sparse.covariances_, dense.covariances_, rtol=1e-10)
    np.testing.assert_allclose(sparse.log_likelihood_history_, dense.log_likelihood_history_, rtol=1e-12)
