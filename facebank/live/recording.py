"""Audio sources of a live recording: a WAV fed alongside in real time, or a microphone.

They append audio to a ``facebank.formats.fbrec.Recorder`` on the session clock; the ``.fbrec`` file format
itself (writer and reader) is ``facebank.formats.fbrec``.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

from ..formats.fbrec import Recorder, read_wav

__all__ = ["WavFeeder", "Microphone"]


class WavFeeder:
    """Feeds a WAV file into a recorder in real time, as a microphone would, from ``start()`` on.

    Its first sample is stamped with the session time at which ``start`` was called; blocks of
    ``block`` samples follow at the file's rate. Reads 16-bit PCM (mono or multi-channel) and 8/24/32-bit
    PCM converted to 16 bit.
    """

    def __init__(self, path: str | os.PathLike, recorder: Recorder, *, block: int = 1024) -> None:
        self.path = Path(path)
        self.samples, self.rate = read_wav(self.path)
        self.recorder = recorder
        self.block = int(block)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.start_time: float | None = None

    def start(self) -> "WavFeeder":
        self.start_time = self.recorder.now()
        self._thread = threading.Thread(target=self._run, name="facebank-wav", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = self.start_time
        n = len(self.samples)
        clock0 = self.recorder.now()
        for i in range(0, n, self.block):
            due = clock0 + i / self.rate
            while not self._stop.is_set():
                wait = due - self.recorder.now()
                if wait <= 0:
                    break
                self._stop.wait(min(wait, 0.05))
            if self._stop.is_set():
                return
            self.recorder.append_audio(self.samples[i:i + self.block], self.rate, t0 + i / self.rate)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


class Microphone:
    """A microphone recorded through ``sounddevice`` (optional: ``available()`` says if it is installed)."""

    def __init__(self, recorder: Recorder, *, rate: int = 48000, channels: int = 1, device=None) -> None:
        self.recorder, self.rate, self.channels, self.device = recorder, int(rate), int(channels), device
        self._stream = None

    @staticmethod
    def available() -> bool:
        try:
            import sounddevice  # noqa: F401
        except Exception:  # noqa: BLE001 - missing module or missing PortAudio library
            return False
        return True

    def start(self) -> "Microphone":
        import sounddevice as sd

        def callback(indata, frames, _time, _status):
            # the block's first sample was captured about one block ago
            self.recorder.append_audio(indata.copy(), self.rate, self.recorder.now() - frames / self.rate)

        self._stream = sd.InputStream(samplerate=self.rate, channels=self.channels, dtype="int16",
                                      device=self.device, callback=callback)
        self._stream.start()
        return self

    def stop(self) -> None:
        if self._stream is not None:
            self._stream.stop()
            self._stream.close()
            self._stream = None


