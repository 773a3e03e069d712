"""``kill -9`` of the server: the client says so within its timeout and carries on with a new
server on the same port; SIGTERM of the server flattens the DM before it exits."""

import signal
import time

import numpy as np
import pytest

from bench_support import Server, free_port
from wavefront_rl.bench.client import BenchClient, BenchTimeout


def test_kill_9_of_the_server_then_a_new_server_on_the_same_port(tmp_path):
    port = free_port()
    first = Server(tmp_path, port, 5.0)
    second = None
    client = BenchClient(first.address, timeout_s=0.3, tries=2)
    try:
        first.wait_up()
        cmd = np.array([20.0, -10.0, 5.0], np.float32)
        client.step(cmd)
        first.stop(signal.SIGKILL)
        start = time.monotonic()
        with pytest.raises(BenchTimeout, match=r"no reply from tcp://127.0.0.1:\d+ within 0.3 s "
                                               r"\(2 tries\); is the bench server running\?"):
            client.step(cmd)
        assert time.monotonic() - start <= 2 * 0.3 + 0.3
        assert client.reconnections == 2
        second = Server(tmp_path, port, 5.0)
        second.wait_up()
        frame, applied = client.step(cmd)  # the same client object: it reconnects by itself
        assert frame.in_focus.shape == (16, 16) and np.array_equal(applied, cmd)
        state = client.state()
        assert state["controller"] == client.client_id
        np.testing.assert_array_equal(state["command_nm"], cmd)
        client.close()
        assert second.stop(signal.SIGTERM) == 0
        log = second.log()
        assert "stopped (SIGTERM): DM flattened (last command max |c| = 0 nm)" in log, log
    finally:
        client.close()
        for s in (first, second):
            if s is not None:
                s.stop(signal.SIGKILL)


@pytest.mark.slow  # 15-30 s on 2 busy cores: two server starts and a NAF training
def test_kill_9_of_the_server_mid_training_then_resume(tmp_path, capsys):
    """``kill -9`` of the server during ``train --bench``: the training says so within its
    client's timeout and keeps its checkpoint and every logged frame; ``train --resume``
    through the restarted server finishes the run, appending to the log."""
    import json

    from test_bench_train import _cfg, _rows
    from wavefront_rl.bench.framelog import read_log
    from wavefront_rl.bench.train import train_on_bench
    from wavefront_rl.cli import main

    port = free_port()
    first = Server(tmp_path, port)
    second = None
    run = tmp_path / "run"
    killed = {}

    def on_update(frames, info):
        if frames == 48:
            first.stop(signal.SIGKILL)
            killed["at"] = time.monotonic()

    try:
        first.wait_up()
        with pytest.raises(BenchTimeout, match=rf"no reply from {first.address} within 0.3 s "
                                               r"\(3 tries\); is the bench server running\?"):
            train_on_bench(_cfg(120), first.address, run, timeout_s=0.3, on_update=on_update,
                           checkpoint_frames=40)
        # 3 tries of 0.3 s, the checkpoint of the last iteration, one try of the flat command
        assert time.monotonic() - killed["at"] <= 3 * 0.3 + 0.3 + 1.5
        assert (f"{run}: stopped; its checkpoint (learning iteration 6) is kept; resume with: "
                f"wavefront-rl train --resume {run} --bench {first.address}") in capsys.readouterr().err
        meta = json.loads((run / "checkpoint.json").read_text())
        assert (meta["frames"], meta["update"], meta["address"]) == (48, 6, first.address)
        before, attrs = read_log(run / "frames.h5")
        assert attrs["frames"] == 48 + 12 + 1 == meta["log_segments"][0][1]
        second = Server(tmp_path, port)
        second.wait_up()
        assert main(["train", "--resume", str(run), "--bench", second.address, "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert f"{run}: 120 frames through {second.address} (72 in " in out, out
        meta = json.loads((run / "checkpoint.json").read_text())
        assert (meta["frames"], meta["update"]) == (120, 15)
        after, attrs = read_log(run / "frames.h5")
        assert attrs["frames"] == 61 + 72 + 18 + 1 and meta["log_segments"] == [[0, 61], [61, 152]]
        for name in ("in_focus", "action", "frame_index", "received_s"):
            np.testing.assert_array_equal(after[name][:61], before[name])
        assert after["frame_index"][61] == 0  # the new server's first frame
        assert [int(r["frames"]) for r in _rows(run)] == list(range(8, 121, 8))
    finally:
        for s in (first, second):
            if s is not None:
                s.stop(signal.SIGKILL)
