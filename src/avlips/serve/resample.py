"""A low-latency streaming resampler for live PCM (a client's 44.1 or 48 kHz to the model's 16 kHz).

The project's resampler (:func:`avlips.media.resample_audio`, soxr at high quality) is right for files, but soxr's
streaming resampler hands its output over in blocks: fed 10 ms chunks from 48 kHz to 16 kHz it holds back 6 to
37 ms (21 ms median) of signal, which a live session's latency would carry. This one evaluates a Kaiser-windowed
sinc low-pass at each output instant from the input samples around it (a table of kernels per phase), so its
delay is fixed at ``zero_crossings / target_rate`` (1.5 ms at 16 kHz) and every output sample leaves as soon as its
input is in; the output does not depend on the chunking. The output is on the input's clock (sample ``k`` is the
signal at ``k / target``, as a file's resampling gives it): the delay is a wait, not a shift. (It had been a shift,
output ``k`` the signal 1.5 ms earlier, and a 1.5 ms shift of the audio moves the GMM's MAP mixture sequence: the
server's lips at 48 kHz differed from ``live``'s on the same file by 15 % of their RMS.) Its MFCC on GRID speech
resampled from 48 kHz differ from those of soxr's one-shot resampling by about 1 % of their RMS (soxr's pass band
reaches a little closer to 8 kHz); it costs about 2 % of a core at 48 kHz.
"""

from __future__ import annotations

import math

import numpy as np

from avlips.errors import InputShapeError


class StreamResampler:
    """Resample mono float PCM chunk by chunk from ``rate`` to ``target`` Hz with a fixed, short delay.

    Output sample ``k`` is the band-limited signal at time ``k / target`` seconds of the input stream (its first
    sample at 0), computed once the input up to ``k / target + delay`` is in.

    Parameters
    ----------
    rate, target
        Input and output sample rates (Hz).
    zero_crossings
        Half-width of the sinc kernel in periods of the lower rate: the delay, and the sharpness of the low-pass.
    cutoff
        Pass band as a fraction of the lower rate's Nyquist frequency.
    beta
        Kaiser window shape (8.6: about -80 dB side lobes).
    """

    def __init__(self, rate: int, target: int, *, zero_crossings: int = 24, cutoff: float = 0.97, beta: float = 8.6):
        if rate <= 0 or target <= 0:
            raise InputShapeError(f"sample rates must be positive, got {rate} and {target}")
        self.rate, self.target = int(rate), int(target)
        self._fc = cutoff * min(self.rate, self.target) / 2.0  # Hz
        self._half = zero_crossings / min(self.rate, self.target)  # seconds either side of the output instant
        self.delay_s = self._half
        self._beta = beta
        self._norm = np.i0(beta)
        # output k's kernel depends on k modulo target / gcd: a table of them when there are few
        self._span = int(math.ceil(self._half * self.rate)) + 1
        self._period = self.target // math.gcd(self.rate, self.target)
        self._table: np.ndarray | None = None
        if self._period <= 2048 and self.rate != self.target:
            k = np.arange(self._period)
            self._table = self._weights(k)
        self._buf = np.zeros(0, dtype=np.float64)
        self._buf_start = 0  # index (input rate) of _buf[0]
        self._n_in = 0
        self._k = 0  # next output sample

    def _kernel(self, dt: np.ndarray) -> np.ndarray:
        """The windowed-sinc weights at ``dt`` seconds from the output instant (0 outside ``[-half, half]``)."""
        u = dt / self._half
        inside = np.abs(u) < 1.0
        window = np.i0(self._beta * np.sqrt(np.where(inside, 1.0 - u * u, 0.0))) / self._norm
        return np.where(inside, 2.0 * self._fc / self.rate * np.sinc(2.0 * self._fc * dt) * window, 0.0)

    def _first(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The instants of outputs ``k`` (seconds on the input clock) and the first input sample each reads."""
        centre = k / self.target
        # the same floor for k and k + period (k * rate / target is exact in integers at k's multiples of period)
        return centre, np.floor(k * self.rate / self.target + 1e-9).astype(np.int64) - self._span + 1

    def _weights(self, k: np.ndarray) -> np.ndarray:
        centre, first = self._first(k)
        idx = first[:, None] + np.arange(2 * self._span)[None, :]
        return self._kernel(centre[:, None] - idx / self.rate)

    def __call__(self, x: np.ndarray, last: bool = False) -> np.ndarray:
        """The output samples now determined by the input so far and ``x`` (with ``last``: all of them, the input's
        end padded with silence)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        self._buf = np.concatenate([self._buf, x]) if self._buf.size else x.copy()
        self._n_in += x.size
        if self.rate == self.target:
            out, self._buf = self._buf, np.zeros(0)
            self._buf_start = self._n_in
            return out.astype(np.float32)
        span = self._span
        if last:  # every output sample whose instant is within the input (a file's count), with silence after it
            stop = int(math.ceil(self._n_in * self.target / self.rate))
            self._buf = np.concatenate([self._buf, np.zeros(span + 1)])
        else:  # output k reads input up to k / target + delay (the kernel's reach)
            stop = int(math.ceil((self._n_in / self.rate - self.delay_s) * self.target))
        k = np.arange(self._k, max(self._k, stop))
        if k.size == 0:
            return np.zeros(0, dtype=np.float32)
        _, first = self._first(k)
        idx = first[:, None] + np.arange(2 * span)[None, :]  # input sample indices
        weights = self._table[k % self._period] if self._table is not None else self._weights(k)
        rel = idx - self._buf_start
        valid = (idx >= 0) & (rel < self._buf.size)
        values = np.where(valid, self._buf[np.clip(rel, 0, max(self._buf.size - 1, 0))], 0.0)
        y = np.einsum("ij,ij->i", weights, values)
        self._k = int(k[-1]) + 1
        # keep what the next outputs can reach
        keep_from = max(0, int(self._first(np.array([self._k]))[1][0]) - 1)
        drop = min(max(0, keep_from - self._buf_start), self._buf.size)
        if drop:
            self._buf = self._buf[drop:]
            self._buf_start += drop
        return y.astype(np.float32)
