import gc
import os
import signal
import time

import numpy as np
import pytest

from chorus.data.video import VideoEncoder, VideoReader, decode_all
from chorus.errors import DataError


def _video(path, n=10, size=16):
    enc = VideoEncoder(path, height=size, width=size, fps=10)
    for i in range(n):
        enc.add(np.full((size, size, 3), 20 * i, np.uint8))
    enc.close()
    return path


def test_reader_in_a_forked_child_neither_hangs_nor_shares_containers(tmp_path):
    p = _video(tmp_path / "a.mp4", size=128)  # large enough for the decoder to start its slice threads
    reader = VideoReader()
    reader.read(p, [0.0, 0.5])  # parent: container open, decoder and scaler threads started
    pid = os.fork()
    if pid == 0:  # child, as a DataLoader worker is
        try:
            frames = reader.read(p, [0.3])
            gc.collect()  # freeing the parent's container here used to wait forever on its threads
            os._exit(0 if abs(frames.mean() - 60) < 5 else 1)
        except BaseException:
            os._exit(2)
    deadline = time.time() + 30
    while time.time() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            assert os.waitstatus_to_exitcode(status) == 0
            break
        time.sleep(0.05)
    else:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        raise AssertionError("forked reader hung")
    assert abs(reader.read(p, [0.9]).mean() - 180) < 5  # the parent's reader still works


def test_decode_window_and_missing_frames(tmp_path):
    p = _video(tmp_path / "a.mp4")
    assert decode_all(p, 0.2, 0.5).shape[0] == 3
    with pytest.raises(DataError, match=r"no frame at t=2\.000s"):
        VideoReader().read(p, [2.0])
    with pytest.raises(DataError, match="even frame sizes"):
        VideoEncoder(tmp_path / "b.mp4", height=15, width=16, fps=10)
