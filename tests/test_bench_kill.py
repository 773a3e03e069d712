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
