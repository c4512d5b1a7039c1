"""Cross-validation folds and the record of which utterances fed each fitted piece of a fold.

The paper's "testing" performance is a leave-20-out cross validation (Section V.A): the utterances are split into
folds of (at most) K, each fold's utterances are converted by a model trained on all the others, and the fold results
are averaged. The "training" performance (closed set) trains on everything and converts everything: one fold whose
test set is its training set.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from avlips.errors import AvlipsError
from avlips.fileio import find_duplicates

T = TypeVar("T")


@dataclass(frozen=True)
class Fold:
    """One train/test split.

    Attributes
    ----------
    index
        Position of the fold in its protocol (0-based).
    train_ids, test_ids
        Utterance ids, each sorted. In the open protocol they are disjoint; in the closed protocol they are equal.
    """

    index: int
    train_ids: tuple[str, ...]
    test_ids: tuple[str, ...]

    def split(self, by_id: Mapping[str, T]) -> tuple[list[T], list[T]]:
        """The fold's training and test items (utterances, streams...) from a mapping by utterance id."""
        return [by_id[i] for i in self.train_ids], [by_id[i] for i in self.test_ids]


@dataclass
class FitRecord:
    """Which utterance ids fed each fitted piece of one fold (eigenlips basis, normalisation, GMM, MCTE, ...).

    Filled in by the code that does the fitting, from the very utterances it passes on, so that a test (or a reader of
    ``report.json``) can check that no test utterance of an open fold reached any of them.
    """

    pieces: dict[str, list[str]] = field(default_factory=dict)

    def add(self, piece: str, ids: Sequence[str]) -> None:
        """Record that ``piece`` was fitted on (or made from) the utterances ``ids``."""
        self.pieces.setdefault(piece, [])
        self.pieces[piece] = sorted(set(self.pieces[piece]) | set(ids))

    def leaked(self, test_ids: Sequence[str]) -> dict[str, list[str]]:
        """The pieces that saw any of ``test_ids``, with the ids they saw (empty when nothing leaked)."""
        test = set(test_ids)
        out = {}
        for piece, ids in self.pieces.items():
            bad = sorted(test.intersection(ids))
            if bad:
                out[piece] = bad
        return out

    def to_dict(self) -> dict[str, list[str]]:
        return {k: list(v) for k, v in sorted(self.pieces.items())}


def leave_k_out_folds(ids: Sequence[str], holdout: int = 20, *, seed: int = 0) -> list[Fold]:
    """Split ``ids`` into test folds of at most ``holdout`` utterances; every id is tested exactly once.

    The folds are deterministic for a seed: the sorted ids are shuffled by ``numpy.random.default_rng(seed)`` and cut
    into ``ceil(N / holdout)`` folds of nearly equal size (sizes differ by at most one).

    Parameters
    ----------
    ids
        Utterance ids; duplicates are an error.
    holdout
        K of the paper's leave-K-out (20 in Section V.A).
    seed
        Seed of the shuffle.

    Returns
    -------
    list of Fold
        The folds, each with the remaining ids as its training set.

    Raises
    ------
    AvlipsError
        When ids repeat, ``holdout`` is not positive, or fewer than two folds would result (nothing left to train on).
    """
    dup = find_duplicates(list(ids))
    if dup:
        raise AvlipsError(f"utterance ids repeat: {dup[:5]}")
    unique = sorted(ids)
    if holdout < 1:
        raise AvlipsError(f"--holdout must be at least 1, got {holdout}")
    n_folds = math.ceil(len(unique) / holdout)
    if n_folds < 2:
        raise AvlipsError(
            f"leave-{holdout}-out needs more than {holdout} utterances to leave any for training; got {len(unique)}"
        )
    order = np.random.default_rng(seed).permutation(len(unique))
    shuffled = [unique[i] for i in order]
    folds = []
    for k, part in enumerate(np.array_split(np.arange(len(unique)), n_folds)):
        test = sorted(shuffled[i] for i in part)
        test_set = set(test)
        train = tuple(i for i in unique if i not in test_set)
        folds.append(Fold(k, train, tuple(test)))
    return folds


def closed_fold(ids: Sequence[str]) -> Fold:
    """The closed-set protocol as one fold: train on every utterance and convert every utterance."""
    unique = tuple(sorted(set(ids)))
    if not unique:
        raise AvlipsError("no utterances to evaluate")
    return Fold(0, unique, unique)
