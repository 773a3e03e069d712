"""HDF5 frame logs: round trip, appending, transitions for a replay buffer, surviving kill -9."""

import signal

import numpy as np
import pytest

from bench_support import read_line, spawn_python
from wavefront_rl.bench import layout
from wavefront_rl.bench.framelog import FrameLog, read_log, replay_batch, transitions
from wavefront_rl.bench.protocol import SCHEMA_VERSION, Frame

DESC = {"schema_version": SCHEMA_VERSION, "name": "test", "detector_pixels": 4,
        "pixels_per_lambda_over_d": 2.0, "wavelength_nm": 500.0, "diversity_pv_waves": 1.0,
        "normalization": "common", "dm_kind": "zernike", "n_actuators": 2,
        "stroke_limit_nm": 100.0, "frame_rate_hz": None, "saturation_level": 3.0,
        "supports_aberration": False, "n_aberration_modes": 0}
SCALE = 50.0


def _frame(i: int) -> Frame:
    rng = np.random.default_rng(i)
    return Frame(rng.uniform(0, 1, (4, 4)).astype(np.float32),
                 rng.uniform(0, 0.1, (4, 4)).astype(np.float32), 1000.0 + i, 0.01, 10 + i)


def _write(log: FrameLog, episodes: int, steps: int) -> list:
    rows = []
    for e in range(episodes):
        for t in range(steps + 1):
            i = log.frames
            cmd = np.array([i, -i], np.float32)
            row = dict(frame=_frame(i), command_nm=cmd, reward=-0.1 * i, strehl=0.01 * i,
                       episode=log.episode + 1 if t == 0 else log.episode, step=t,
                       truncated=t == steps, action=None if t == 0 else cmd / SCALE)
            log.append(**row)
            rows.append(row)
    return rows


def test_a_log_round_trips_and_appends(tmp_path):
    path = tmp_path / "frames.h5"
    with FrameLog(path, DESC, SCALE) as log:
        rows = _write(log, 2, 3)
    with FrameLog(path, DESC, SCALE) as log:  # appended to, episodes numbered on
        assert log.frames == 8 and log.episode == 1
        rows += _write(log, 1, 3)
    cols, attrs = read_log(path)
    assert attrs["frames"] == 12 and attrs["description"] == DESC and attrs["n_actuators"] == 2
    assert attrs["action_scale_nm"] == SCALE and attrs["strehl_definition"] == "on_axis"
    np.testing.assert_array_equal(cols["in_focus"], np.stack([r["frame"].in_focus for r in rows]))
    np.testing.assert_array_equal(cols["diversity"][5], rows[5]["frame"].diversity)
    np.testing.assert_array_equal(cols["command_nm"][:, 0], np.arange(12))
    np.testing.assert_array_equal(cols["episode"], np.repeat([0, 1, 2], 4))
    np.testing.assert_array_equal(cols["frame_index"], 10 + np.arange(12))
    np.testing.assert_array_equal(cols["timestamp_s"], 1000.0 + np.arange(12))
    assert np.isnan(cols["action"][4]).all() and cols["action"][5][0] == np.float32(5 / SCALE)
    assert cols["truncated"].sum() == 3 and np.all(cols["received_s"] > 1e9)


def test_another_benchs_log_is_refused(tmp_path):
    path = tmp_path / "frames.h5"
    FrameLog(path, DESC, SCALE).close()
    with pytest.raises(ValueError, match="another bench description; give a new file"):
        FrameLog(path, {**DESC, "n_actuators": 3}, SCALE)


def test_transitions_are_the_environment_layout(tmp_path):
    path = tmp_path / "frames.h5"
    with FrameLog(path, DESC, SCALE) as log:
        rows = _write(log, 2, 3)
    ts = list(transitions(path))
    assert len(ts) == 6  # 3 steps per episode: none across the episode boundary
    params = layout.bench_params(DESC, SCALE)
    first = ts[0]
    np.testing.assert_array_equal(first["obs"], layout.observation(rows[0]["frame"], [0, 0], params))
    np.testing.assert_array_equal(first["next_obs"],
                                  layout.observation(rows[1]["frame"], [1 / SCALE, -1 / SCALE], params))
    np.testing.assert_allclose(first["action"], [1 / SCALE, -1 / SCALE])
    assert first["reward"] == np.float32(-0.1) and [t["truncated"] for t in ts[:3]] == [False, False, True]
    batch = replay_batch(path)
    assert batch["obs"].shape == (6, 2 * 16 + 2) and batch["action"].shape == (6, 2)
    assert batch["reward"].dtype == np.float32


WRITER = """
import sys, numpy as np
sys.path.insert(0, {tests!r})
from test_bench_framelog import DESC, SCALE, _frame
from wavefront_rl.bench.framelog import FrameLog
log = FrameLog({path!r}, DESC, SCALE)
i = 0
while True:
    log.append(_frame(i), np.array([i, -i], np.float32), -0.1, 0.1, 0, i, False)
    print("wrote", i + 1, flush=True)
    i += 1
"""


def test_a_log_survives_kill_9_and_is_appended_to_after(tmp_path):
    from pathlib import Path

    path = tmp_path / "frames.h5"
    proc = spawn_python(WRITER.format(tests=str(Path(__file__).parent), path=str(path)))
    try:
        written = int(read_line(proc, "wrote 200").split()[1])
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    cols, attrs = read_log(path)
    n = attrs["frames"]
    assert n >= written  # every frame it reported written is there
    np.testing.assert_array_equal(cols["command_nm"][:, 0], np.arange(n))
    np.testing.assert_array_equal(cols["in_focus"][n - 1], _frame(n - 1).in_focus)
    with FrameLog(path, DESC, SCALE) as log:
        log.append(_frame(0), np.zeros(2, np.float32), 0.0, 0.0, 1, 0, False)
    assert read_log(path)[1]["frames"] == n + 1
