"""Real-time conversion: speech (and lip AUs) streamed in, lips PCA frames out with a fixed look-ahead.

:class:`StreamingConverter` is the API; :func:`~avlips.streaming.live.run_live` plays a file through it (the
``avlips live`` command). The pieces are usable on their own: :class:`StreamingMFCC` (the offline MFCC, frame by
frame), :class:`StreamingWindows` (Δ and ΔΔ), :class:`WindowedMLPG` (Eq. 5 over sliding windows),
:class:`StreamingFaceAU` and :class:`AuClock` (lip AUs from a camera, on the MFCC clock).
"""

from avlips.modes import MODES
from avlips.streaming.au import AuClock, StreamingFaceAU
from avlips.streaming.converter import StreamingConverter
from avlips.streaming.mfcc import MfccParams, StreamingMFCC
from avlips.streaming.mlpg import WindowedMLPG, mlpg_windows
from avlips.streaming.windows import StreamingWindows, WindowSums

__all__ = [
    "MODES",
    "AuClock",
    "MfccParams",
    "StreamingConverter",
    "StreamingFaceAU",
    "StreamingMFCC",
    "StreamingWindows",
    "WindowSums",
    "WindowedMLPG",
    "mlpg_windows",
]
