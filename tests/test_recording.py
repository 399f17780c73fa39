"""The crash-safe session file: round trip, torn tails, kill -9 mid-session, audio on the session clock."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.formats.fbrec import Recorder, read_recording, read_wav, write_wav
from facebank.live.recording import WavFeeder

REPO = Path(__file__).resolve().parents[1]


def _record(path, frames=50, k=4, n=3, audio=True):
    rng = np.random.default_rng(0)
    markers = rng.normal(size=(frames, k, 3))
    markers[5, 1] = np.nan
    weights = rng.uniform(size=(frames, n))
    with Recorder(path, markers=[f"m{i}" for i in range(k)], dims=3, names=[f"e{i}" for i in range(n)],
                  units="mm", rate=100.0, extra={"input": "facebank"}) as rec:
        rec.append_meta({"neutral": markers[0]})
        for i in range(frames):
            head = np.eye(4) if i % 2 else None
            rec.append_frame(i, 0.01 * i + 0.001, 3.0 + 0.01 * i, markers[i], weights[i], head)
            if i == 10:
                rec.flush()
        if audio:
            rec.append_audio(np.arange(-800, 800, dtype=np.int16), 16000, 0.05)
            rec.append_audio(np.full(160, 7, np.int16), 16000, 0.15)
    return markers, weights


def test_round_trip(tmp_path):
    path = tmp_path / "s.fbrec"
    markers, weights = _record(path)
    r = read_recording(path)
    assert r.n_frames == 50 and r.torn_bytes == 0 and r.end == {}
    np.testing.assert_array_equal(r.frames, np.arange(50))
    np.testing.assert_allclose(r.times, 0.01 * np.arange(50) + 0.001)
    np.testing.assert_allclose(r.sender_times, 3.0 + 0.01 * np.arange(50))
    np.testing.assert_allclose(r.markers, markers.astype(np.float32))
    assert np.isnan(r.markers[5, 1]).all()
    np.testing.assert_allclose(r.weights, weights.astype(np.float32))
    assert r.names == ("e0", "e1", "e2") and r.marker_names == ("m0", "m1", "m2", "m3")
    assert r.head_pose.shape == (50, 4, 4)
    np.testing.assert_allclose(r.neutral, markers[0])
    samples, rate, start = r.audio
    assert rate == 16000 and start == pytest.approx(0.05)
    assert len(samples) == 1600 + 160  # the second block starts 0.1 s = 1600 samples later
    assert samples[0, 0] == -800 and samples[-1, 0] == 7
    take = r.take
    assert take.units == "mm" and take.rate == 100.0 and take.n_markers == 4
    np.testing.assert_allclose(take.times, r.times)


def test_read_take_and_solve_accept_a_session(tmp_path):
    from facebank.formats import read_take

    path = tmp_path / "s.fbrec"
    _record(path, audio=False)
    take = read_take(path)
    assert take.n_frames == 50 and take.source == str(path)


@pytest.mark.parametrize("cut", [1, 7, 12, 13, 100, 1000])
def test_torn_tail_reads_back_the_complete_chunks(tmp_path, cut):
    path = tmp_path / "s.fbrec"
    _record(path, audio=False)
    data = path.read_bytes()
    torn = tmp_path / "torn.fbrec"
    torn.write_bytes(data[:-cut])
    r = read_recording(torn)
    assert r.torn_bytes > 0 and r.end is None
    assert r.n_frames in (11, 50)  # the chunk flushed at frame 10, or everything when only ENDS was cut
    np.testing.assert_array_equal(r.frames, np.arange(r.n_frames))


def _chunks(data: bytes) -> list[tuple[bytes, int, int]]:
    """(tag, offset, end) of every chunk of a clean file."""
    hlen = struct.unpack_from("<I", data, 8)[0]
    pos, out = 6 + 6 + hlen + 4, []
    while pos < len(data):
        tag, length, _ = struct.unpack_from("<4sII", data, pos)
        out.append((tag, pos, pos + 12 + length))
        pos += 12 + length
    return out


def test_corrupt_last_frames_chunk_is_reported_and_the_end_chunk_still_read(tmp_path):
    path = tmp_path / "s.fbrec"
    _record(path, audio=False)
    data = bytearray(path.read_bytes())
    frms = [c for c in _chunks(bytes(data)) if c[0] == b"FRMS"]
    data[frms[-1][2] - 40] ^= 0xFF  # inside the last frames chunk
    (tmp_path / "bad.fbrec").write_bytes(bytes(data))
    with pytest.warns(UserWarning, match=r"bad\.fbrec: 1 corrupt chunk\(s\) skipped \(first at byte \d+, \d+ bytes "
                                         r"in all\): 39 frame\(s\) lost"):
        r = read_recording(tmp_path / "bad.fbrec")
    assert r.n_frames == 11 and r.frames_lost == 39 and r.end == {} and r.torn_bytes == 0


def test_a_corrupt_chunk_in_the_middle_loses_only_its_frames(tmp_path):
    """One bad chunk once dropped every later chunk unreported (471 of 589 frames gone, exit 0)."""
    path = tmp_path / "s.fbrec"
    rng = np.random.default_rng(1)
    with Recorder(path, markers=["a", "b"], dims=3, names=["x"], rate=60.0) as rec:
        for i in range(60):
            rec.append_frame(i, i / 60, i / 60, rng.normal(size=(2, 3)), rng.random(1))
            if i % 10 == 9:
                rec.flush()  # six chunks of ten frames
    data = bytearray(path.read_bytes())
    frms = [c for c in _chunks(bytes(data)) if c[0] == b"FRMS"]
    assert len(frms) == 6
    data[frms[1][1] + 30] ^= 0x55  # the second chunk's payload
    data[frms[3][1] + 1] ^= 0x55   # the fourth chunk's tag: its header no longer reads
    bad = tmp_path / "bad.fbrec"
    bad.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match=r"2 corrupt chunk\(s\) skipped .*: 20 frame\(s\) lost; the frames after "
                                         r"them are read"):
        r = read_recording(bad)
    assert r.frames.tolist() == list(range(10)) + list(range(20, 30)) + list(range(40, 60))
    assert r.frames_lost == 20 and [d[0] for d in r.damage] == [frms[1][1], frms[3][1]]
    assert r.end == {} and r.take.n_frames == 40


@pytest.mark.parametrize("field, value, message", [
    ("markers", 5, r"header\.markers: expected a list of names, got 5"),
    ("names", ["a", 3], r"header\.names: expected a list of names"),
    ("dims", "3", r"header\.dims: expected 2 or 3, got '3'"),
    ("rate", "fast", r"header\.rate: expected a frame rate >= 0 \(0 = unknown\), got 'fast'"),
    ("units", 1, r"header\.units: expected a string, got 1"),
])
def test_header_fields_of_the_wrong_type(tmp_path, field, value, message):
    import json
    import zlib

    header = {"format": "facebank session", "version": 1, "markers": ["a"], "dims": 3, "names": ["x"],
              "units": "mm", "rate": 60.0, field: value}
    js = json.dumps(header).encode()
    f = tmp_path / "h.fbrec"
    f.write_bytes(b"FBREC\0" + struct.pack("<HI", 1, len(js)) + js + struct.pack("<I", zlib.crc32(js)))
    with pytest.raises(FacebankError, match=message):
        read_recording(f)


@pytest.mark.parametrize("start", [float("nan"), float("inf"), 1e15])
def test_audio_with_an_impossible_start_is_skipped(tmp_path, start):
    path = tmp_path / "a.fbrec"
    with Recorder(path, markers=["a"], dims=3, names=["x"], rate=60.0) as rec:
        rec.append_frame(0, 0.0, 0.0, np.zeros((1, 3)), np.zeros(1))
        rec.append_audio(np.ones(100, np.int16), 8000, 0.0)
        rec.append_audio(np.ones(100, np.int16), 8000, start)
    with pytest.warns(UserWarning, match=r"1 audio chunk\(s\) with an impossible start, rate or size skipped"):
        r = read_recording(path)
    samples, rate, t0 = r.audio
    assert samples.shape == (100, 1) and rate == 8000 and t0 == 0.0


def test_audio_far_outside_the_session_is_left_out(tmp_path):
    """A start of a day later passes the field check but would ask for gigabytes of silence."""
    path = tmp_path / "a.fbrec"
    with Recorder(path, markers=["a"], dims=3, names=["x"], rate=60.0) as rec:
        rec.append_frame(0, 0.0, 0.0, np.zeros((1, 3)), np.zeros(1))
        rec.append_frame(1, 1.0, 1.0, np.zeros((1, 3)), np.zeros(1))
        rec.append_audio(np.ones(100, np.int16), 48000, 0.0)
        rec.append_audio(np.ones(100, np.int16), 48000, 86400.0)
    samples, _, _ = read_recording(path).audio
    assert samples.shape == (100, 1)


def test_bad_headers(tmp_path):
    f = tmp_path / "x.fbrec"
    f.write_bytes(b"hello")
    with pytest.raises(FacebankError, match="not a facebank session"):
        read_recording(f)
    _record(f, audio=False)
    data = bytearray(f.read_bytes())
    data[20] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(FacebankError, match="header is corrupt"):
        read_recording(f)
    with pytest.raises(FacebankError, match="flush_interval"):
        Recorder(tmp_path / "y.fbrec", markers=[], dims=3, names=["a"], flush_interval=2.0)


_CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    from facebank.formats.fbrec import Recorder
    rate = 200.0
    rec = Recorder(sys.argv[1], markers=["a", "b", "c"], dims=3, names=["w0", "w1"], units="mm", rate=rate,
                   flush_interval=0.25)
    t0 = time.perf_counter()
    i = 0
    while True:
        due = t0 + i / rate
        while time.perf_counter() < due:
            time.sleep(0.0005)
        rec.append_frame(i, rec.now(), i / rate, np.full((3, 3), float(i)), np.array([i, -i], float))
        print(i, flush=True)
        i += 1
""")


def test_kill_9_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "crash.fbrec"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(REPO)], stdout=subprocess.PIPE, text=True)
    last = -1
    try:
        deadline = time.monotonic() + 60
        while last < 300 and time.monotonic() < deadline:  # 1.5 s of frames at 200 Hz
            line = proc.stdout.readline()
            if not line:
                break
            last = int(line)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert last >= 300, "the child did not record"
    r = read_recording(path)
    n = r.n_frames
    lost = last + 1 - n
    print(f"kill -9 after frame {last}: {n} frames read back, {lost} lost ({lost / 200:.3f} s at 200 Hz), "
          f"torn tail {r.torn_bytes} bytes")
    assert n > 0 and r.end is None
    np.testing.assert_array_equal(r.frames, np.arange(n))  # a clean prefix, nothing out of place
    np.testing.assert_array_equal(r.markers[:, 0, 0], np.arange(n, dtype=np.float32))
    assert lost <= 200  # at most one second's frames


def test_wav_feeder_records_audio_on_the_session_clock(tmp_path):
    rate = 8000
    tone = (np.sin(np.arange(2400) / 5) * 10000).astype(np.int16)  # 0.3 s
    wav = write_wav(tmp_path / "a.wav", tone, rate)
    s, r = read_wav(wav)
    assert r == rate and s.shape == (2400, 1)
    path = tmp_path / "s.fbrec"
    with Recorder(path, markers=[], dims=3, names=["a"]) as rec:
        feeder = WavFeeder(wav, rec, block=400).start()
        t_start = feeder.start_time
        deadline = time.monotonic() + 20
        while feeder._thread.is_alive() and time.monotonic() < deadline:
            rec.append_frame(0, rec.now(), 0.0, None, np.zeros(1))
            time.sleep(0.02)
        feeder.stop()
    got = read_recording(path)
    samples, arate, start = got.audio
    assert arate == rate and start == pytest.approx(t_start)
    np.testing.assert_array_equal(samples[:, 0], tone)


def test_bad_wav(tmp_path):
    f = tmp_path / "x.wav"
    f.write_bytes(b"RIFF....")
    with pytest.raises(FacebankError, match="not a readable PCM WAV"):
        read_wav(f)


def test_frames_chunk_layout_is_documented(tmp_path):
    # the docstring's layout, read by hand: header, then FRMS with u32 count + int64 frames ...
    path = tmp_path / "s.fbrec"
    with Recorder(path, markers=["a"], dims=3, names=["w"]) as rec:
        rec.append_frame(42, 0.5, 1.5, np.ones((1, 3)), np.array([0.25]))
    data = path.read_bytes()
    assert data[:6] == b"FBREC\0"
    (version, hlen) = struct.unpack_from("<HI", data, 6)
    pos = 12 + hlen + 4
    tag, length, _crc = struct.unpack_from("<4sII", data, pos)
    assert version == 1 and tag == b"FRMS"
    count, frame = struct.unpack_from("<Iq", data, pos + 12)
    assert (count, frame) == (1, 42)
