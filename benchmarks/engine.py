"""Speed of the conversion engine, side by side with its peers, in one run (``make bench``).

Run from the project root (one process; other load on the machine changes the figures)::

    nice .venv/bin/python benchmarks/engine.py            # the sizes of the goals
    nice .venv/bin/python benchmarks/engine.py --quick    # small sizes, a few seconds

(a) MLPG: :func:`avlips.model.mlpg.mlpg` against ``nnmnkwii.paramgen.mlpg``, T = 600 frames, 20 dimensions, static +
    delta (goal: at least 10 times faster). Best of several repeats, after a warm-up call (the first call compiles).
    Both of avlips' solvers: the compiled kernels (training, and any process that has loaded them) and LAPACK's banded
    Cholesky (a one-off conversion of a short clip, which never pays numba's 0.4 s load).
(b) One diagonal EM iteration: :class:`avlips.model.gmm.JointGMM` against scikit-learn's ``GaussianMixture`` on
    200,000 frames x 91 dimensions x 64 components from the same initial parameters (goal: at most half its time).
    The time per iteration is ``(t(3 iterations) - t(1 iteration)) / 2`` of whole ``fit`` calls, so set-up is not
    counted; both final models are scored on the same frames.
(c) One MCTE epoch (:func:`avlips.model.mcte.train_mcte`) over 300 utterances x 600 frames, 20 lips dimensions with
    delta, 64 components (the MAP sequences are computed once before, as the paper says, and timed apart).

The data are random (a random GMM's samples; smooth random utterances), generated here; nothing is read from disk.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from collections.abc import Callable

import numpy as np
from scipy.ndimage import gaussian_filter1d

from avlips.model.gmm import JointGMM
from avlips.model.mcte import train_mcte
from avlips.model.mlpg import mlpg
from avlips.streams import STATIC_DELTA, JointLayout, apply_windows, default_streams


def best_time(fn: Callable[[], object], *, repeat: int, number: int) -> float:
    """Best mean seconds per call over ``repeat`` rounds of ``number`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def bench_mlpg(T: int, D: int, repeat: int) -> list[tuple[str, str, str]]:
    from nnmnkwii.paramgen import mlpg as nnmnkwii_mlpg

    import avlips.model.kernels  # noqa: F401  (loaded, as in training: mlpg then uses the compiled kernels)
    import avlips.model.mlpg as mlpg_module

    rng = np.random.default_rng(0)
    mean = rng.standard_normal((T, 2 * D))
    var = rng.uniform(0.05, 2.0, (T, 2 * D))
    theirs = nnmnkwii_mlpg(mean, var, STATIC_DELTA)
    t_theirs = best_time(lambda: nnmnkwii_mlpg(mean, var, STATIC_DELTA), repeat=repeat, number=10)
    label = f"MLPG T={T} D={D} static+delta"
    rows = [(label, "nnmnkwii.paramgen.mlpg", f"{1e3 * t_theirs:.3f} ms")]
    solvers = {"avlips mlpg, compiled kernels": mlpg, "avlips mlpg, LAPACK": mlpg_module._lapack_mlpg}
    for name, solve in solvers.items():
        ours = solve(mean, var, STATIC_DELTA)  # warm-up: compiles (or loads the cached) kernels
        diff = float(np.abs(ours - theirs).max() / np.abs(theirs).max())
        t_ours = best_time(lambda s=solve: s(mean, var, STATIC_DELTA), repeat=repeat, number=50)  # type: ignore[misc]
        rows.append(
            (label, name, f"{1e3 * t_ours:.3f} ms  ({t_theirs / t_ours:.1f}x faster; max rel. diff {diff:.1e})")
        )
    return rows


def random_gmm_frames(n: int, d: int, m: int, rng: np.random.Generator) -> np.ndarray:
    centres = rng.standard_normal((m, d)) * 2.0
    scales = rng.uniform(0.3, 1.5, (m, d))
    labels = rng.integers(0, m, n)
    return centres[labels] + scales[labels] * rng.standard_normal((n, d))


def bench_em(n: int, m: int) -> list[tuple[str, str, str]]:
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    warnings.filterwarnings("ignore", category=ConvergenceWarning)  # 1 and 3 iterations on purpose

    layout = JointLayout(default_streams())
    d = layout.dim
    rng = np.random.default_rng(1)
    X = random_gmm_frames(n, d, m, rng)
    w0 = np.full(m, 1.0 / m)
    mu0 = X[rng.choice(n, m, replace=False)]
    prec0 = np.broadcast_to(1.0 / X.var(axis=0), (m, d)).copy()

    def ours(iters: int) -> JointGMM:
        g = JointGMM(m, layout=layout, max_iter=iters, tol=0.0, reg_covar=1e-9)
        g.weights_init, g.means_init, g.precisions_init = w0, mu0, prec0
        return g.fit(X)

    def sk(iters: int) -> GaussianMixture:
        g = GaussianMixture(
            m,
            covariance_type="diag",
            max_iter=iters,
            tol=0.0,
            reg_covar=0.0,
            weights_init=w0,
            means_init=mu0,
            precisions_init=prec0,
        )
        return g.fit(X)

    rows = []
    times = {}
    for name, fit, score in (
        ("scikit-learn GaussianMixture", sk, lambda g: float(g.score(X))),
        ("avlips JointGMM", ours, lambda g: float(g.score(X))),
    ):
        t0 = time.perf_counter()
        fit(1)
        t1 = time.perf_counter()
        g3 = fit(3)
        t3 = time.perf_counter()
        per_iter = ((t3 - t1) - (t1 - t0)) / 2.0
        times[name] = per_iter
        rows.append((name, per_iter, score(g3)))
    label = f"EM iteration diag N={n} D={d} M={m}"
    t_sk = times["scikit-learn GaussianMixture"]
    out = []
    for name, per_iter, ll in rows:
        extra = f"  ({per_iter / t_sk:.2f}x sklearn's time)" if name.startswith("avlips") else ""
        out.append((label, name, f"{per_iter:.3f} s/iter, log-lik after 3 iter {ll:.8f}{extra}"))
    return out


def bench_mcte(n_utt: int, T: int, m: int) -> list[tuple[str, str, str]]:
    layout = JointLayout(default_streams())
    rng = np.random.default_rng(2)
    utts = []
    for _ in range(n_utt):
        s = gaussian_filter1d(rng.standard_normal((T, 8)), sigma=8.0, axis=0) * 8.0
        mfcc = s @ rng.standard_normal((8, 13)) * 0.5 + 0.1 * rng.standard_normal((T, 13))
        au = np.tanh(s[:, :4])
        lips = np.tanh(s @ rng.standard_normal((8, 20)) * 0.3)
        utts.append({"mfcc": mfcc, "au": au, "lips": lips})
    frames = np.concatenate(
        [layout.stack({sp.name: apply_windows(u[sp.name], sp.windows) for sp in layout.streams}) for u in utts[:40]]
    )
    gmm = JointGMM(m, layout=layout, max_iter=3, random_state=0).fit(frames)
    prepared = [
        {
            "mfcc": apply_windows(u["mfcc"], layout.spec("mfcc").windows),
            "au": apply_windows(u["au"], layout.spec("au").windows),
            "lips": u["lips"],
        }
        for u in utts
    ]
    stamps: list[float] = []
    t0 = time.perf_counter()
    res = train_mcte(
        gmm, prepared, epochs=1, mode="speech+au", callback=lambda e, loss: stamps.append(time.perf_counter())
    )
    t_end = time.perf_counter()
    setup = stamps[0] - t0  # MAP sequences + the ML loss
    epoch = stamps[1] - stamps[0]  # updates + the loss after the epoch (one more forward pass per utterance)
    label = f"MCTE {n_utt} utts x {T} frames, lips 20+20, M={m}"
    return [
        (label, "MAP sequences + ML loss", f"{setup:.2f} s"),
        (
            label,
            "one epoch (+ its loss)",
            f"{epoch:.2f} s  (loss {res.loss_history[0]:.1f} -> {res.loss_history[1]:.1f})",
        ),
        (label, "train_mcte total", f"{t_end - t0:.2f} s"),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (seconds): a smoke test, not the goals")
    args = parser.parse_args()
    if args.quick:
        sizes = {"em": (20_000, 16), "mcte": (30, 600, 16), "repeat": 3}
    else:
        sizes = {"em": (200_000, 64), "mcte": (300, 600, 64), "repeat": 7}
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}")
    rows = bench_mlpg(600, 20, sizes["repeat"])
    rows += bench_em(*sizes["em"])
    rows += bench_mcte(*sizes["mcte"])
    w1 = max(len(r[0]) for r in rows)
    w2 = max(len(r[1]) for r in rows)
    print(f"{'benchmark':<{w1}}  {'what':<{w2}}  result")
    for a, b, c in rows:
        print(f"{a:<{w1}}  {b:<{w2}}  {c}")


if __name__ == "__main__":
    main()
