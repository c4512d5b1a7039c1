"""A small synthetic corpus and its features, made once per test session for the synthetic-corpus tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from avlips.corpus import UtteranceFeatures, extract_corpus, load_features_dir
from avlips.synth.corpus import SynthCorpus, write_synth_corpus

N_UTTERANCES = 8


@pytest.fixture(scope="session")
def synth_corpus(tmp_path_factory: pytest.TempPathFactory) -> SynthCorpus:
    """Eight synthetic utterances (seed 0) in a temporary folder."""
    out: Path = tmp_path_factory.mktemp("synth") / "corpus"
    return write_synth_corpus(out, n_utterances=N_UTTERANCES, seed=0, quiet=True)


@pytest.fixture(scope="session")
def synth_features(synth_corpus: SynthCorpus, tmp_path_factory: pytest.TempPathFactory) -> list[UtteranceFeatures]:
    """The corpus's extracted features (MFCC, AUs, mouth crops), in corpus order."""
    out = tmp_path_factory.mktemp("synth") / "features"
    summary = extract_corpus(synth_corpus.directory, out, quiet=True)
    assert summary.ok, summary.report()
    features = {f.id: f for f in load_features_dir(out)}
    return [features[i] for i in synth_corpus.ids]
