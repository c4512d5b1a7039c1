"""Incremental MFCC: the offline MFCC of :func:`avlips.features.audio.mfcc`, computed as audio arrives.

The offline analysis is librosa's centred framing with zero padding, so frame ``t`` is centred on sample
``t * hop``. That framing is causal up to half a window: frame ``t`` depends only on samples
``[t * hop - win/2, t * hop + win/2)`` (the analysis window is zero-padded to ``n_fft`` around its middle, so samples
beyond half a *window* never count, however large ``n_fft`` is). This class keeps those few samples in a buffer, so a
frame comes out as soon as its last sample is in, and its numbers are the offline ones (to rounding, ~1e-12) whatever
the chunk sizes. The offline log has a fixed power floor (no ``top_db`` clipping relative to the loudest frame,
which would need the whole signal), so no frame depends on the future beyond its own window.
"""

from __future__ import annotations

import numpy as np

from avlips.errors import InputShapeError
from avlips.features.audio import MfccParams, dct_matrix, mel_filters, periodic_hann

__all__ = ["MfccParams", "StreamingMFCC"]  # MfccParams is features.audio's, re-exported for the streaming API


class StreamingMFCC:
    """MFCC frames from audio pushed in chunks of any size; the same frames as the offline analysis.

    Parameters
    ----------
    params
        The analysis settings (:meth:`MfccParams.from_config`).

    Notes
    -----
    ``push`` returns the frames completed by the new samples, ``flush`` the last ones (their right halves padded with
    zeros, as librosa's centred framing does). Over a whole stream the frames number ``1 + n_samples // hop``, the
    offline count. Memory is one window of samples, whatever the length of the stream.
    """

    def __init__(self, params: MfccParams) -> None:
        if params.win_length > params.n_fft or params.hop_length <= 0:
            raise InputShapeError(f"MFCC window {params.win_length} longer than n_fft {params.n_fft} or bad hop")
        if params.window != "hann":
            raise InputShapeError(f"the MFCC analysis uses a Hann window, not {params.window!r}")
        self.params = params
        dtype = np.dtype(np.float64)
        self._dtype = dtype
        self._window = periodic_hann(params.win_length).astype(dtype)
        # the offline filterbank itself (float32, as librosa's), so both analyses filter alike
        self._mel = mel_filters(params).astype(dtype)
        self._mel_t = np.ascontiguousarray(self._mel.T)
        # the orthonormal DCT-II as a matrix (n_mels, n_mfcc), the offline analysis's own
        self._dct = dct_matrix(params.n_mels, params.n_mfcc)
        # Frame t's window starts at sample t*hop - left: librosa pads n_fft // 2 in front, then centres the window
        # of win_length inside the n_fft frame.
        self._left = params.n_fft // 2 - (params.n_fft - params.win_length) // 2
        self._buffer = np.zeros(self._left, dtype=dtype)  # the zero padding before the stream
        self._buffer_start = -self._left  # stream index of self._buffer[0]
        self._n_samples = 0
        self._next_frame = 0
        self._flushed = False
        self._frame_index = np.arange(64)[:, None] * params.hop_length + np.arange(params.win_length)[None, :]

    @property
    def frames_out(self) -> int:
        """How many frames have been returned so far."""
        return self._next_frame

    @property
    def samples_in(self) -> int:
        """How many samples have been pushed so far."""
        return self._n_samples

    @property
    def lookahead_samples(self) -> int:
        """Samples after a frame's centre that it needs (half a window)."""
        return self.params.win_length - self._left

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Add mono samples; return the ``(k, n_mfcc)`` frames they complete (``k`` may be 0)."""
        if self._flushed:
            raise InputShapeError("the MFCC stream was flushed; start a new one")
        x = np.asarray(samples)
        if x.ndim != 1:
            raise InputShapeError(f"audio chunks must be 1-D mono samples, got shape {x.shape}")
        if x.size and not np.all(np.isfinite(x)):
            raise InputShapeError("audio chunk holds NaN or infinite samples")
        # the offline analysis reads float32 samples and computes in float64
        self._buffer = np.concatenate([self._buffer, x.astype(np.float32, copy=False).astype(np.float64)])
        self._n_samples += x.size
        # frame t is complete once samples up to t*hop - left + win_length are in
        available = self._buffer_start + self._buffer.size
        last = (available - self.params.win_length + self._left) // self.params.hop_length  # last complete frame
        return self._emit(last + 1)

    def flush(self) -> np.ndarray:
        """Pad the end with zeros and return the remaining frames; the stream is then closed."""
        if self._flushed:
            return np.zeros((0, self.params.n_mfcc))
        n_total = 1 + self._n_samples // self.params.hop_length
        self._buffer = np.concatenate([self._buffer, np.zeros(self.params.win_length, dtype=self._dtype)])
        out = self._emit(n_total)
        self._flushed = True
        return out

    def _emit(self, stop: int) -> np.ndarray:
        p = self.params
        start = self._next_frame
        if stop <= start:
            return np.zeros((0, p.n_mfcc))
        if stop - start > self._frame_index.shape[0]:
            n = max(stop - start, 2 * self._frame_index.shape[0])
            self._frame_index = np.arange(n)[:, None] * p.hop_length + np.arange(p.win_length)[None, :]
        offset = start * p.hop_length - self._left - self._buffer_start
        idx = offset + self._frame_index[: stop - start]
        frames = self._buffer[idx] * self._window
        # librosa centres the window in the n_fft frame; padding at the end instead is a circular shift of the
        # same frame, which changes only the phase of its spectrum, never the power used here (and numpy's and
        # scipy's FFTs are the same pocketfft)
        spec = np.fft.rfft(frames, n=p.n_fft, axis=1)
        power = spec.real**2 + spec.imag**2
        log_mel = 10.0 * np.log10(np.maximum(p.power_floor, power @ self._mel_t))  # (k, n_mels), ref = 1
        coef = log_mel @ self._dct  # the orthonormal DCT-II, first n_mfcc coefficients
        self._next_frame = stop
        # drop the samples no later frame needs
        keep_from = stop * p.hop_length - self._left - self._buffer_start
        if keep_from > 0:
            self._buffer = self._buffer[keep_from:]
            self._buffer_start += keep_from
        return np.ascontiguousarray(coef, dtype=np.float64)
