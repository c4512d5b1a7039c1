"""Speech with phoneme timings from espeak-ng, and GRID-like sentences to speak.

espeak-ng comes bundled with its data in ``espeakng-loader``; it is driven through ctypes in synchronous mode with
phoneme events enabled, so one call returns the 22050 Hz waveform together with the start of every phoneme (eSpeak
mnemonics such as ``p``, ``'eI``, ``_:``).

libespeak-ng keeps hidden state from one utterance to the next (its pitch flutter runs on, and re-initialising does
not reset it), so the same text would come out a few samples different depending on what was said before. For
output that depends only on the arguments, every synthesis loads a private copy of the library (copied to a
temporary folder, so the dynamic loader gives it fresh static state), seeds its random generator, and unloads it
afterwards; that costs about 40 ms per utterance. Syntheses run one at a time under a lock.
"""

from __future__ import annotations

import ctypes
import shutil
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avlips.errors import AvlipsError

# The GRID corpus grammar (Cooke et al. 2006): command colour preposition letter digit adverb. The letter W is
# left out, as in GRID (its name is three syllables).
GRID_GRAMMAR: tuple[tuple[str, ...], ...] = (
    ("bin", "lay", "place", "set"),
    ("blue", "green", "red", "white"),
    ("at", "by", "in", "with"),
    tuple("abcdefghijklmnopqrstuvxyz"),
    ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"),
    ("again", "now", "please", "soon"),
)

# How espeak-ng should read a letter so that it says the letter's name ("a" alone is the article, /@/).
_LETTER_TEXT = {"a": "eh"}

# Values from espeak-ng's speak_lib.h (API revision 12).
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_PHONEME_EVENTS = 0x0001
_EVENT_LIST_TERMINATED = 0
_EVENT_PHONEME = 7
_POS_CHARACTER = 1
_CHARS_UTF8 = 1
_PARAM_RATE = 1
_PARAM_PITCH = 3

PAUSE = "_"
"""The label of silence (before, between and after words) in :attr:`Speech.phonemes`."""


class SpeechError(AvlipsError):
    """espeak-ng cannot be loaded or fails to synthesise."""


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    # espeak_EVENT of speak_lib.h
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),  # milliseconds from the start of the output
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    ]


_Callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


@dataclass(frozen=True)
class Speech:
    """A synthesised utterance: the waveform and when each phoneme starts and ends.

    Attributes
    ----------
    text : str
        What was spoken.
    samples : numpy.ndarray
        float32 ``(N,)`` mono waveform in [-1, 1].
    sample_rate : int
        Samples per second (22050 for espeak-ng).
    phonemes : tuple of str
        eSpeak phoneme mnemonics with stress marks removed (``eI``, ``p``, ...); :data:`PAUSE` for silence.
    starts, ends : numpy.ndarray
        float64 ``(P,)`` seconds; contiguous (``ends[i] == starts[i + 1]``), covering ``[0, duration]``.
    """

    text: str
    samples: np.ndarray
    sample_rate: int
    phonemes: tuple[str, ...]
    starts: np.ndarray
    ends: np.ndarray

    @property
    def duration(self) -> float:
        """Length of the waveform in seconds."""
        return float(self.samples.shape[0]) / self.sample_rate


class _Espeak:
    """A freshly loaded private copy of libespeak-ng, initialised for synchronous synthesis with phoneme events.

    Use as a context manager; the library is unloaded on exit.
    """

    def __init__(self, workdir: Path) -> None:
        try:
            import espeakng_loader
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise SpeechError(f"espeakng-loader is missing ({exc}); reinstall avlips with its dependencies") from None
        lib_path = espeakng_loader.get_library_path()
        try:
            data_path = espeakng_loader.get_data_path()
        except RuntimeError as exc:
            raise SpeechError(f"cannot find espeak-ng's data ({exc})") from exc
        try:
            private = workdir / "libespeak-ng-private.so"
            shutil.copyfile(lib_path, private)
            self.lib = ctypes.CDLL(str(private))
        except OSError:
            # A temporary folder mounted noexec: the library itself, unloaded after use, also starts fresh
            # unless something else in the process holds it open.
            try:
                self.lib = ctypes.CDLL(lib_path)
            except OSError as exc:
                raise SpeechError(f"{lib_path}: cannot load espeak-ng ({exc})") from exc
        self._loaded = True
        lib = self.lib
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Terminate.argtypes = []
        lib.espeak_Terminate.restype = ctypes.c_int
        lib.espeak_ng_SetRandSeed.argtypes = [ctypes.c_long]
        lib.espeak_ng_SetRandSeed.restype = None
        lib.espeak_SetSynthCallback.argtypes = [_Callback]
        lib.espeak_SetSynthCallback.restype = None
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetVoiceByName.restype = ctypes.c_int
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_SetParameter.restype = ctypes.c_int
        lib.espeak_Synth.argtypes = [
            ctypes.c_char_p,
            ctypes.c_size_t,
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.c_uint,
            ctypes.c_uint,
            ctypes.c_void_p,
            ctypes.c_void_p,
        ]
        lib.espeak_Synth.restype = ctypes.c_int
        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, data_path.encode(), _INITIALIZE_PHONEME_EVENTS)
        if rate <= 0:
            self.close()
            raise SpeechError(f"{data_path}: espeak-ng failed to initialise (returned {rate})")
        self.sample_rate = int(rate)
        lib.espeak_ng_SetRandSeed(0)
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, str]] = []
        # The ctypes callback object must outlive the synthesis, so it is kept on the instance.
        self._callback = _Callback(self._on_synth)
        lib.espeak_SetSynthCallback(self._callback)

    def close(self) -> None:
        if not getattr(self, "_loaded", False):
            return
        self._loaded = False
        self.lib.espeak_Terminate()
        import _ctypes

        unload = getattr(_ctypes, "dlclose", None) or getattr(_ctypes, "FreeLibrary", None)
        if unload is not None:
            unload(self.lib._handle)

    def __enter__(self) -> _Espeak:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_synth(self, wav: Any, n: int, events: Any) -> int:
        if n > 0 and wav:
            self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
        i = 0
        while events[i].type != _EVENT_LIST_TERMINATED:
            ev = events[i]
            if ev.type == _EVENT_PHONEME:
                name = bytes(ev.id.string).split(b"\0", 1)[0].decode("utf-8", "replace")
                self._events.append((int(ev.audio_position), name))
            i += 1
        return 0  # 0 = carry on synthesising

    def synth(self, text: str, *, voice: str, rate: int, pitch: int) -> tuple[np.ndarray, list[tuple[int, str]]]:
        if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise SpeechError(f"espeak-ng has no voice {voice!r}")
        self.lib.espeak_SetParameter(_PARAM_RATE, int(rate), 0)
        self.lib.espeak_SetParameter(_PARAM_PITCH, int(pitch), 0)
        self._chunks, self._events = [], []
        data = text.encode("utf-8")
        err = self.lib.espeak_Synth(data, len(data) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        if err != 0:
            raise SpeechError(f"espeak-ng failed to synthesise {text!r} (error {err})")
        audio = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return audio, self._events


_lock = threading.Lock()


def synthesize(text: str, *, voice: str = "en", rate: int = 175, pitch: int = 50) -> Speech:
    """Speak ``text`` with espeak-ng and return the waveform with its phoneme timings.

    Parameters
    ----------
    text : str
        Text to speak (UTF-8).
    voice : str
        espeak-ng voice name (default ``"en"``).
    rate : int
        Speaking rate in words per minute (espeak-ng accepts 80 to 450).
    pitch : int
        Base pitch, 0 to 100 (50 is the voice's default).

    Returns
    -------
    Speech
        float32 samples at 22050 Hz and contiguous phoneme segments covering the whole waveform: a leading
        :data:`PAUSE` up to the first phoneme, and pauses wherever espeak-ng reports one.

    Raises
    ------
    SpeechError
        If espeak-ng cannot be loaded, has no such voice, or produces no audio.
    """
    if not text.strip():
        raise SpeechError("nothing to speak: the text is empty")
    with _lock, tempfile.TemporaryDirectory(prefix="avlips-espeak-") as tmp, _Espeak(Path(tmp)) as engine:
        raw, events = engine.synth(text, voice=voice, rate=rate, pitch=pitch)
        sample_rate = engine.sample_rate
    if raw.size == 0 or not events:
        raise SpeechError(f"espeak-ng produced no speech for {text!r}")
    duration = raw.shape[0] / sample_rate
    names: list[str] = []
    starts: list[float] = []
    for pos_ms, name in events:
        label = _clean(name)
        t = min(pos_ms / 1000.0, duration)
        if starts and t <= starts[-1]:
            # A zero-length phoneme (espeak reports some at the same position): keep the later label's slot.
            names[-1] = label if label != PAUSE else names[-1]
            continue
        if names and label == PAUSE and names[-1] == PAUSE:
            continue
        names.append(label)
        starts.append(t)
    if starts[0] > 0.0:
        names.insert(0, PAUSE)
        starts.insert(0, 0.0)
    start_arr = np.asarray(starts, dtype=np.float64)
    end_arr = np.append(start_arr[1:], duration)
    keep = end_arr > start_arr
    samples = (raw.astype(np.float32) / 32768.0).astype(np.float32)
    return Speech(
        text=text,
        samples=samples,
        sample_rate=sample_rate,
        phonemes=tuple(n for n, k in zip(names, keep, strict=True) if k),
        starts=start_arr[keep],
        ends=end_arr[keep],
    )


def _clean(mnemonic: str) -> str:
    """Strip stress and syllable marks; every pause-like mnemonic (``_``, ``_:``, ``_!``) becomes :data:`PAUSE`."""
    name = mnemonic.replace("'", "").replace(",", "").replace("%", "").replace("=", "")
    if not name or name.startswith("_"):
        return PAUSE
    return name


def random_sentence(rng: np.random.Generator) -> str:
    """Draw a GRID-like sentence, command colour preposition letter digit adverb: ``"place blue at f two now"``."""
    return " ".join(str(words[int(rng.integers(len(words)))]) for words in GRID_GRAMMAR)


def speakable(sentence: str) -> str:
    """The text to give espeak-ng for a GRID-like sentence, so that single letters are said by name."""
    return " ".join(_LETTER_TEXT.get(w, w) if len(w) == 1 else w for w in sentence.split())
