"""A synthetic talking-head corpus with known mouth parameters: test data and the built-in demo's speaker.

- :mod:`avlips.synth.speech`: espeak-ng speech with phoneme timings; GRID-like sentences.
- :mod:`avlips.synth.articulation`: phonemes to five mouth parameters with Cohen-Massaro coarticulation; what each
  of the paper's four lip AUs should follow.
- :mod:`avlips.synth.face`: a real face photo (``skimage.data.astronaut()``) whose mouth follows the parameters.
- :mod:`avlips.synth.corpus`: clips (mp4 with audio) and their ground truth on disk; ``avlips synth-corpus``.
- :mod:`avlips.synth.validate`: how closely extracted AUs follow the ground truth.
"""
