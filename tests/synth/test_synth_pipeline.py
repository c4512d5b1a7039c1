"""The whole method on the synthetic corpus: extract, train, convert; and the built-in demo end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avlips.corpus import UtteranceFeatures
from avlips.demo import MODES, run_demo
from avlips.evaluation.metrics import pool, score_utterance
from avlips.media import read_video
from avlips.model.convert import Converter
from avlips.synth.corpus import SynthCorpus
from avlips.training import TrainSettings, prepare_utterance, train_model


@pytest.mark.slow
def test_converted_lips_beat_the_mean_trajectory(
    synth_corpus: SynthCorpus, synth_features: list[UtteranceFeatures]
) -> None:
    train, test = synth_features[:-2], synth_features[-2:]
    # the default GMM recipe, MCTE included (the paper's best; ML with the lips' delta-delta windows overshoots)
    model = train_model(train, TrainSettings(mixtures=8, max_iter=40, converter="gmm"), quiet=True)
    prepared_train = [prepare_utterance(u, model) for u in train]
    mean = np.concatenate([p.lips[p.valid] for p in prepared_train]).mean(axis=0)
    prepared = [prepare_utterance(u, model) for u in test]
    assert all(p.valid.all() for p in prepared)
    baseline = pool([score_utterance(p.id, np.tile(mean, (len(p.lips), 1)), p.lips) for p in prepared]).mse
    for mode in MODES:
        converter = Converter(model, mode)  # each mode with its own MCTE-refined lips
        err = pool([score_utterance(p.id, converter.convert(p.inputs), p.lips) for p in prepared])
        print(f"\n{mode}: MSE {err.mse:.4g} (mean baseline {baseline:.4g}), correlation {err.corr:.3f}")
        assert err.mse < 0.7 * baseline, mode


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = run_demo(out, n_utterances=4, heldout=1, mixtures=2, quiet=True)
    saved = json.loads((out / "results.json").read_text())
    assert saved["errors"]["baseline"]["mse"] > 0
    for criterion in ("ml", "mcte"):
        for mode in MODES:
            assert np.isfinite(saved["errors"][criterion][mode]["mse"])
    assert set(saved["au_correlations"]) == set(result.au_correlations) and len(result.au_correlations) == 4
    both = read_video(out / "heldout-speech+au.mp4")
    speech = read_video(out / "heldout-speech.mp4")
    assert both.frames.shape[2] == 2 * speech.frames.shape[2]  # side by side: original | converted
    assert abs(both.n_frames - speech.n_frames) <= 2
    assert (out / "model-ml.npz").is_file() and (out / "model-mcte.npz").is_file()
