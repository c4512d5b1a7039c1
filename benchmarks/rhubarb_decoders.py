"""Rhubarb cues from the predicted lip shape: the documented rules against two learned decoders, on unseen utterances.

MODEL must come from ``avlips train FEATURES -o MODEL --heldout K --seed S``: its K held-out utterances (the same draw)
are converted from speech, and their cues from the predicted ARKit weights compared frame by frame with the cues of
the true video (both by :func:`avlips.visemes.frame_shapes`, hysteresis and minimum duration included, X on the
pauses of the utterance's audio as ``animate`` and ``evaluate`` give it: both agree there by construction, so every
decoder below is fitted and scored on the speech frames, outside the pauses). The decoders
are fitted and scored by 2-fold cross-validation over those K utterances (even against odd), never on their own
utterances: a multinomial logistic regression from the predicted weights and the five viseme features to the true
cue (per frame, no hysteresis), and the rules on the predicted weights mapped, name by name, onto the truth's
distribution (quantile mapping).

``--in-sample`` also fits a multinomial logistic regression from the predicted weights and features to the true cue
on the model's own training utterances (their speech frames, converted by the model as it converts any other: many
more frames than the held-out halves, at the price of in-sample predictions) and scores it on the K held-out
utterances frame by frame and through a Viterbi decoder whose transition prior between consecutive speech frames is
counted on the training cues (weights 0.5, 1 and 2 on its log).

``--classifiers`` also trains two classifiers of the true cue directly from speech, on the true cues of the model's
own training utterances (many more frames than the held-out halves), and scores them on the K held-out utterances:
a multinomial logistic regression on the last hidden layer of the model's speech network, and a two-layer MLP on the
stacked MFCC context the network reads (+-200 ms). They bound what speech tells about these cues: where a
classifier trained for the cue itself does no better than the rules, the rules are not what falls short.

    python benchmarks/rhubarb_decoders.py MODEL FEATURES_DIR [--heldout 20] [--seed 0] [--in-sample] [--classifiers]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.neural_network import MLPClassifier

from avlips.avatar import avatar_track, shape_target, speech_pauses
from avlips.corpus import load_features_dir
from avlips.model.convert import convert_targets
from avlips.model.inputs import normalized_statics, utterance_streams
from avlips.model.io import LipsModel
from avlips.model.neural import _forward_hidden
from avlips.visemes import frame_shapes, viseme_features


def quantile_map(source: np.ndarray, target: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Each column of ``x`` through the quantiles of ``source`` onto those of ``target``."""
    qs = np.linspace(0, 1, 101)
    a, b = np.quantile(source, qs, axis=0), np.quantile(target, qs, axis=0)
    ramp = np.arange(qs.size) * 1e-12  # strictly increasing, for flat stretches
    return np.column_stack([np.interp(x[:, k], a[:, k] + ramp, b[:, k]) for k in range(x.shape[1])])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("features")
    ap.add_argument("--heldout", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--classifiers", action="store_true", help="also classifiers trained on the training cues")
    ap.add_argument("--in-sample", action="store_true", help="also a decoder of the predicted weights fitted on the "
                    "training utterances, frame by frame and by Viterbi")  # fmt: skip
    args = ap.parse_args()
    feats = load_features_dir(args.features)
    pick = set(np.random.default_rng(args.seed).choice(len(feats), args.heldout, replace=False).tolist())
    held = [u for i, u in enumerate(feats) if i in pick]
    model = LipsModel.load(args.model, samples=False)
    trained = set(model.training.settings.get("utterance_ids", []))
    if trained & {u.id for u in held}:
        raise SystemExit(
            "the model trained on some of these utterances: give the --heldout and --seed it was trained with"
        )
    target = shape_target(model)
    assert target.calibration is not None and target.basis.neutral_ is not None
    rate = model.feature_config.frame_rate
    rows = []  # (predicted weights, true weights, true cues, rule cues, times, pauses) on the frames with a face
    for u in held:
        a = utterance_streams(u, model)
        pred = convert_targets(model, {"mfcc": a["mfcc"]}, "speech", shape=True)
        coefs = np.concatenate([np.repeat(pred["shape"][:1], a.first_frame, axis=0), pred["shape"]])
        times = np.asarray(u.video_times, dtype=np.float64)
        end = (len(coefs) - 1) / rate
        keep = np.asarray(u.face_valid, dtype=bool) & (times >= 0) & (times <= end)
        truth = target.calibration.weights(u.lip_shape - u.lip_neutral + target.basis.neutral_)
        weights = avatar_track(target, coefs, rate, np.clip(times, 0.0, end)).arkit
        pauses = speech_pauses(target, u.mfcc, rate, times)
        if pauses is None:
            raise SystemExit(f"{args.model}: the model has no pause level (trained before it): train it again")
        rows.append((weights[keep], truth[keep], frame_shapes(truth, times, pauses=pauses)[keep],
                     frame_shapes(weights, times, pauses=pauses)[keep], times[keep], pauses[keep]))  # fmt: skip
    total = sum(len(r[2]) for r in rows)
    truth_cues = np.concatenate([r[2] for r in rows])
    print(f"{len(held)} utterances, {total} frames; true cues: "
          + ", ".join(f"{c} {np.mean(truth_cues == c):.1%}" for c in sorted(set(truth_cues))))  # fmt: skip
    spoken = sum(int((~r[5]).sum()) for r in rows)
    print(f"{total - spoken} frames in pauses (X in both), {spoken} speech frames")
    print(f"rules on the predicted weights: {sum((r[2] == r[3]).sum() for r in rows) / total:.1%} of all frames, "
          f"{sum((r[2] == r[3])[~r[5]].sum() for r in rows) / spoken:.1%} of the speech frames")  # fmt: skip
    halves = [
        ([r for i, r in enumerate(rows) if i % 2 != h], [r for i, r in enumerate(rows) if i % 2 == h]) for h in (0, 1)
    ]

    def features(w: np.ndarray) -> np.ndarray:
        return np.hstack([viseme_features(w), w])

    for C in (0.1, 1.0):
        agree = 0
        for fit, test in halves:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                lr = LogisticRegression(C=C, max_iter=2000).fit(np.vstack([features(r[0][~r[5]]) for r in fit]),
                                                                np.concatenate([r[2][~r[5]] for r in fit]))  # fmt: skip
            agree += sum(int((lr.predict(features(r[0][~r[5]])) == r[2][~r[5]]).sum()) for r in test if (~r[5]).any())
        print(f"logistic regression (C={C}): {agree / spoken:.1%} of the speech frames")
    agree = 0
    for fit, test in halves:
        source, dest = np.vstack([r[0] for r in fit]), np.vstack([r[1] for r in fit])
        agree += sum(
            int((frame_shapes(quantile_map(source, dest, r[0]), r[4], pauses=r[5]) == r[2])[~r[5]].sum()) for r in test
        )
    print(f"rules on the quantile-mapped weights: {agree / spoken:.1%} of the speech frames")
    if args.in_sample:
        in_sample_decoders(model, [u for u in feats if u.id in trained], held)
    if args.classifiers:
        speech_classifiers(model, [u for u in feats if u.id in trained], held)


def predicted_frames(model: LipsModel, u: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At the frames of ``u``'s video with a face: the weights predicted from speech, the true cues and whether the
    frame is in a pause (both tracks X there)."""
    target = shape_target(model)
    assert target.calibration is not None and target.basis.neutral_ is not None
    rate = model.feature_config.frame_rate
    a = utterance_streams(u, model)  # type: ignore[arg-type]
    pred = convert_targets(model, {"mfcc": a["mfcc"]}, "speech", shape=True)
    coefs = np.concatenate([np.repeat(pred["shape"][:1], a.first_frame, axis=0), pred["shape"]])
    times = np.asarray(u.video_times, dtype=np.float64)  # type: ignore[attr-defined]
    end = (len(coefs) - 1) / rate
    keep = np.asarray(u.face_valid, dtype=bool) & (times >= 0) & (times <= end)  # type: ignore[attr-defined]
    truth = target.calibration.weights(u.lip_shape - u.lip_neutral + target.basis.neutral_)  # type: ignore[attr-defined]
    weights = avatar_track(target, coefs, rate, np.clip(times, 0.0, end)).arkit
    pauses = speech_pauses(target, u.mfcc, rate, times)  # type: ignore[attr-defined]
    assert pauses is not None
    return weights[keep], frame_shapes(truth, times, pauses=pauses)[keep], pauses[keep]


def viterbi(log_emission: np.ndarray, log_transition: np.ndarray) -> np.ndarray:
    """The most likely state path ``(n,)`` of an HMM with these per-frame log emissions ``(n, K)`` (flat start)."""
    n, k = log_emission.shape
    score, back = log_emission[0].copy(), np.zeros((n, k), dtype=np.int64)
    for t in range(1, n):
        total = score[:, None] + log_transition
        back[t] = total.argmax(axis=0)
        score = total.max(axis=0) + log_emission[t]
    path = np.zeros(n, dtype=np.int64)
    path[-1] = int(score.argmax())
    for t in range(n - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


def in_sample_decoders(model: LipsModel, train: list[object], held: list[object]) -> None:
    """A logistic regression of the true cue on the predicted weights of ``train``'s speech frames, scored on
    ``held``'s frame by frame and by Viterbi (the transition prior counted on ``train``'s cues)."""
    fit = [predicted_frames(model, u) for u in train]
    test = [predicted_frames(model, u) for u in held]

    def features(w: np.ndarray) -> np.ndarray:
        return np.hstack([viseme_features(w), w])

    x = np.vstack([features(w[~p]) for w, _, p in fit])
    y = np.concatenate([c[~p] for _, c, p in fit])
    classes = sorted(set(y.tolist()))
    index = {c: i for i, c in enumerate(classes)}
    counts = np.ones((len(classes), len(classes)))  # add-one: every transition possible
    for _, c, p in fit:
        for i in range(1, len(c)):
            if not (p[i] or p[i - 1]):
                counts[index[c[i - 1]], index[c[i]]] += 1
    log_t = np.log(counts / counts.sum(axis=1, keepdims=True))
    n_speech = sum(int((~p).sum()) for _, _, p in test)
    for C in (0.1, 1.0):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lr = LogisticRegression(C=C, max_iter=3000).fit(x, y)
        assert list(lr.classes_) == classes
        agree = {"frame by frame": 0, **{f"Viterbi, prior weight {k:g}": 0 for k in (0.5, 1.0, 2.0)}}
        for w, c, p in test:
            speech = np.flatnonzero(~p)
            if speech.size == 0:
                continue
            agree["frame by frame"] += int((lr.predict(features(w[speech])) == c[speech]).sum())
            log_e = lr.predict_log_proba(features(w[speech]))
            runs = np.split(np.arange(speech.size), np.flatnonzero(np.diff(speech) > 1) + 1)
            for k in (0.5, 1.0, 2.0):
                path = np.concatenate([viterbi(log_e[r], k * log_t) for r in runs])
                agree[f"Viterbi, prior weight {k:g}"] += int((np.array(classes)[path] == c[speech]).sum())
        shares = ", ".join(f"{name} {n / n_speech:.1%}" for name, n in agree.items())
        print(f"logistic regression (C={C}) fitted on {len(y)} speech frames of {len(train)} training utterances: "
              f"{shares} of the held-out speech frames")  # fmt: skip


def speech_frames(model: LipsModel, u: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At the speech frames (outside the pauses) of ``u``'s video with a face: the speech network's stacked inputs,
    its last hidden layer, and the true cue (the rules on the video's own lip shape)."""
    target = shape_target(model)
    assert target.calibration is not None and target.basis.neutral_ is not None
    net = model.neural
    a = utterance_streams(u, model)  # type: ignore[arg-type]
    x = net.stack_inputs(normalized_statics(model.normalization, {"mfcc": a["mfcc"]}), "speech")
    hidden = _forward_hidden(net._net("speech").members[0], x)[0]  # the layer the shape head reads
    rate = model.feature_config.frame_rate
    times = np.asarray(u.video_times, dtype=np.float64)  # type: ignore[attr-defined]
    end = (a.first_frame + len(x) - 1) / rate
    pauses = speech_pauses(target, u.mfcc, rate, times)  # type: ignore[attr-defined]
    assert pauses is not None
    keep = np.asarray(u.face_valid, dtype=bool) & (times >= 0) & (times <= end) & ~pauses  # type: ignore[attr-defined]
    idx = np.clip(np.round(times * rate).astype(int) - a.first_frame, 0, len(x) - 1)[keep]
    truth = target.calibration.weights(u.lip_shape - u.lip_neutral + target.basis.neutral_)  # type: ignore[attr-defined]
    return x[idx], hidden[idx], frame_shapes(truth, times, pauses=pauses)[keep]


def speech_classifiers(model: LipsModel, train: list[object], held: list[object]) -> None:
    """Two classifiers of the true cue from speech, trained on ``train``'s frames and scored on ``held``'s."""
    fit = [speech_frames(model, u) for u in train]
    test = [speech_frames(model, u) for u in held]
    y_fit, y_test = np.concatenate([f[2] for f in fit]), np.concatenate([f[2] for f in test])
    for name, k, clf in (
        ("logistic regression on the speech network's last hidden layer", 1, LogisticRegression(C=0.1, max_iter=500)),
        ("MLP (256, 256) on the stacked MFCC context", 0,
         MLPClassifier((256, 256), alpha=1e-3, max_iter=60, early_stopping=True, random_state=0)),
    ):  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            clf.fit(np.vstack([f[k] for f in fit]), y_fit)
        held_acc = float(np.mean(clf.predict(np.vstack([f[k] for f in test])) == y_test))
        train_acc = float(np.mean(clf.predict(np.vstack([f[k] for f in fit])) == y_fit))
        print(f"{name}, trained on {len(y_fit)} speech frames of {len(train)} utterances: {held_acc:.1%} of the "
              "held-out speech frames "
              f"(on its own training frames {train_acc:.1%})")  # fmt: skip


if __name__ == "__main__":
    main()
