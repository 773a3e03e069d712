"""A real bench server process: frames, bad requests, one controller, the watchdog, the safety layer."""

import json
import signal
import time

import numpy as np
import pytest
import zmq

from bench_support import WATCHDOG_S, read_line, spawn_python
from wavefront_rl.bench import messages
from wavefront_rl.bench.client import BenchClient, BenchError
from wavefront_rl.bench.safety import SafeBench, SafetyLimits, SaturatedFrame

#: A client in its own process: takes control, sets the DM, then waits (to be killed).
CHILD = """
import sys, time, numpy as np
from wavefront_rl.bench.client import BenchClient
from wavefront_rl.bench.safety import SafeBench
print("ready", flush=True)
address = sys.stdin.readline().strip()
with SafeBench(BenchClient(address)) as bench, bench.on_signals():
    bench.step(np.array([30.0, -20.0, 10.0], np.float32))
    print("applied", bench.client.client_id, flush=True)
    time.sleep(60)
"""


@pytest.fixture(scope="module", autouse=True)
def children():
    """Two client processes, started with the module's first test so that their imports
    overlap the other tests."""
    procs = [spawn_python(CHILD), spawn_python(CHILD)]
    yield procs
    for p in procs:
        p.kill()
        p.wait()


@pytest.fixture
def client(bench_server):
    c = BenchClient(bench_server.address, timeout_s=2.0)
    yield c
    if not c.closed:  # a SafeBench closes its client itself
        try:
            c.release()
        except BenchError:
            pass  # another client holds it: not ours to free
        c.close()


def _wait_flat(observer: BenchClient, timeout_s: float) -> tuple[dict, float]:
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        state = observer.state()
        if not np.any(state["command_nm"]):
            return state, time.monotonic() - start
        time.sleep(0.01)
    raise AssertionError(f"DM not flat after {timeout_s} s: {observer.state()}")


def test_frames_round_trip(client):
    d = client.describe()
    assert (d["n_actuators"], d["detector_pixels"], d["name"]) == (3, 16, "simulated")
    cmd = np.array([10.0, -5.0, 2.5], np.float32)
    frame, applied = client.step(cmd)
    assert frame.in_focus.shape == frame.diversity.shape == (16, 16)
    assert frame.in_focus.dtype == np.float32 and 0.05 < frame.in_focus.max() <= 3.0
    assert frame.timestamp_s == pytest.approx(time.time(), abs=5)
    np.testing.assert_array_equal(applied, cmd)
    state = client.state()
    assert state["controller"] == client.client_id
    np.testing.assert_array_equal(state["command_nm"], cmd)
    assert client.grab().frame_index == frame.frame_index + 1
    client.release()
    state = client.state()
    assert state["controller"] is None and state["last_flatten"] == "release"
    assert not np.any(state["command_nm"])


def _raw(address: str, frames: list) -> dict:
    with zmq.Context() as ctx, ctx.socket(zmq.REQ) as s:
        s.setsockopt(zmq.LINGER, 0)
        s.connect(address)
        s.send_multipart(frames)
        assert s.poll(5000), "no reply"
        return json.loads(s.recv_multipart()[0])


def test_bad_requests_get_one_line_errors_and_the_server_keeps_serving(bench_server, client):
    step = lambda arrays, **h: messages.encode({"type": "step", "client": "raw", **h}, arrays)
    good = step({"command_nm": np.zeros(3, np.float32)})
    head = json.loads(good[0])
    cases = [
        ([b"\x00garbage"], "bad_request", "JSON object"),
        ([json.dumps({**head, "schema": 99}).encode(), good[1]], "schema", "speaks schema 1"),
        ([json.dumps({**head, "type": "explode"}).encode(), good[1]], "bad_request", "must be one of"),
        ([json.dumps({k: v for k, v in head.items() if k != "client"}).encode(), good[1]],
         "bad_request", "needs 'client'"),
        (step({"command_nm": np.zeros(4, np.float32)}), "refused", r"shape (3,)"),
        (step({"command_nm": np.array([0, np.nan, 0], np.float32)}), "refused", "finite"),
        (step({"command_nm": np.array([0, 1e6, 0], np.float32)}), "refused", "stroke limit"),
        (step({}), "bad_request", "needs the array 'command_nm'"),
        (good[:1], "bad_request", "lists 1 array(s) but the message has 0"),
        (good + [b"extra"], "bad_request", "lists 1 array(s) but the message has 2"),
    ]
    before = client.state()["errors"]
    for frames, code, text in cases:
        reply = _raw(bench_server.address, frames)
        assert reply["type"] == "error" and reply["code"] == code, (text, reply)
        assert text in reply["error"] and "\n" not in reply["error"]
    state = client.state()
    assert state["errors"] == before + len(cases)
    assert not np.any(state["command_nm"])  # nothing was applied
    assert _raw(bench_server.address, messages.encode({"type": "release", "client": "raw"}))["type"] == "ok"
    assert client.describe()["n_actuators"] == 3  # still serving


def test_a_second_client_is_told_the_bench_is_busy(bench_server, client):
    other = BenchClient(bench_server.address, timeout_s=2.0)
    try:
        client.step(np.full(3, 5.0, np.float32))
        with pytest.raises(BenchError, match=f"controlled by client {client.client_id}") as e:
            other.step(np.zeros(3, np.float32))
        assert e.value.code == "busy" and "\n" not in str(e.value)
        assert other.state()["controller"] == client.client_id  # read-only requests are open
        assert other.describe()["n_actuators"] == 3
        client.release()
        other.step(np.full(3, 1.0, np.float32))
        assert other.state()["controller"] == other.client_id
    finally:
        other.release()
        other.close()


def test_dropped_and_saturated_frames_are_taken_again(client):
    with SafeBench(client, SafetyLimits(frame_retries=2)) as bench:
        cmd = np.array([5.0, 0.0, 0.0], np.float32)
        client.inject_fault("drop")
        frame, applied, _ = bench.step(cmd)
        assert bench.counts["dropped"] == 1 and frame.in_focus.max() < 3.0
        np.testing.assert_array_equal(applied, cmd)
        client.inject_fault("saturate")
        frame, _, _ = bench.step(cmd)
        assert bench.counts["saturated"] == 1 and frame.in_focus.max() < 3.0
        client.inject_fault("saturate", frames=3)  # the frame and both retries
        with pytest.raises(SaturatedFrame, match="3 frames in a row reached the saturation level 3"):
            bench.step(cmd)
        assert bench.step(cmd)[0].in_focus.max() < 3.0  # the fault is over
        with pytest.raises(ValueError, match="must be finite"):
            bench.step(np.array([np.nan, 0.0, 0.0]))
        np.testing.assert_array_equal(client.state()["command_nm"], cmd)  # the NaN never left


def test_slew_limit_and_the_watchdog_seen_by_a_live_client(bench_server, client):
    """The watchdog frees a silent client's bench; its next command is limited again from the
    flat DM (slew 15 nm) and sent; a client that keeps talking is never flattened."""
    with SafeBench(client, SafetyLimits(slew_nm=15.0)) as bench:
        target = np.array([40.0, 0.0, -40.0], np.float32)
        _, applied, limited = bench.step(target)
        assert limited and np.array_equal(applied, [15.0, 0.0, -15.0])
        _, applied, _ = bench.step(target)
        assert np.array_equal(applied, [30.0, 0.0, -30.0])
        time.sleep(WATCHDOG_S + 0.3)
        assert client.state()["last_flatten"] == "watchdog"
        _, applied, _ = bench.step(target)
        assert bench.counts["watchdog"] == 1 and np.array_equal(applied, [15.0, 0.0, -15.0])
        for _ in range(15):  # 1.5 watchdog times of requests 0.1 s apart
            time.sleep(0.1)
            bench.step(target)
        assert bench.counts["watchdog"] == 1
        np.testing.assert_array_equal(client.state()["command_nm"], target)
        time.sleep(WATCHDOG_S + 0.3)  # silent again: an aberration change is sent again
        bench.introduce_aberration(np.array([10.0, 0.0, 0.0], np.float32))
        assert bench.counts["watchdog"] == 2 and client.state()["controller"] == client.client_id


def _child_takes_control(child, address: str, observer: BenchClient) -> str:
    read_line(child, "ready")
    child.stdin.write(address + "\n")
    child.stdin.flush()
    child_id = read_line(child, "applied").split()[1]
    state = observer.state()
    assert state["controller"] == child_id
    np.testing.assert_array_equal(state["command_nm"], [30.0, -20.0, 10.0])
    return child_id


def test_kill_9_of_the_client_the_watchdog_flattens_the_dm(bench_server, children):
    observer = BenchClient(bench_server.address, timeout_s=2.0)
    try:
        _child_takes_control(children[0], bench_server.address, observer)
        children[0].send_signal(signal.SIGKILL)
        children[0].wait()
        state, elapsed = _wait_flat(observer, 5.0)
        assert elapsed <= WATCHDOG_S + 0.3  # and a tick, with room for a loaded machine
        assert state["controller"] is None and state["last_flatten"] == "watchdog"
    finally:
        observer.close()


def test_sigterm_of_the_client_flattens_and_releases_at_once(bench_server, children):
    observer = BenchClient(bench_server.address, timeout_s=2.0)
    try:
        _child_takes_control(children[1], bench_server.address, observer)
        children[1].send_signal(signal.SIGTERM)
        assert children[1].wait(10) == 128 + signal.SIGTERM
        state = observer.state()  # at once: no waiting for the watchdog
        assert not np.any(state["command_nm"])
        assert state["controller"] is None and state["last_flatten"] == "release"
    finally:
        observer.close()
