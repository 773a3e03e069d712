"""The bench layer in one process: the simulated bench against the simulator, the wire format,
the safety layer's limits, the environment layout on frames."""

import json
import time

import jax
import numpy as np
import pytest

from wavefront_rl.bench import layout, messages
from wavefront_rl.bench.protocol import (Bench, FrameDropped, check_command, validate_description)
from wavefront_rl.bench.safety import SafetyLimits, limit_command
from wavefront_rl.bench.simulated import SimulatedBench
from wavefront_rl.env import core
from wavefront_rl.env.gym_env import PhaseDiversityEnv
from wavefront_rl.env.params import EnvParams

PARAMS = EnvParams(n_modes=5, n_actuators=3, snr=50.0, action_scale_nm=120.0)


@pytest.fixture(scope="module")
def bench():
    return SimulatedBench(PARAMS, seed=3)


def test_the_simulated_bench_is_a_bench_and_describes_itself(bench):
    assert isinstance(bench, Bench)
    d = validate_description(bench.describe())
    assert (d["n_actuators"], d["detector_pixels"], d["stroke_limit_nm"]) == (3, 16, 120.0)
    assert d["n_aberration_modes"] == 5 and d["saturation_level"] == 3.0
    json.dumps(d)  # JSON values only
    with pytest.raises(ValueError, match="'stroke_limit_nm' must be a finite number > 0"):
        validate_description({**d, "stroke_limit_nm": -1.0})
    with pytest.raises(ValueError, match="lacks \\['n_actuators'\\]"):
        validate_description({k: v for k, v in d.items() if k != "n_actuators"})


def test_frames_are_the_simulators_observation_reward_and_strehl(bench):
    """Frame i of a bench seeded s is core.observe with key fold_in(split(PRNGKey(s))[1], i),
    and the layout turns it into the simulator's observation, measured Strehl and reward."""
    action = np.array([0.3, -0.5, 1.0], np.float32)
    bench.apply(layout.command_nm(action, PARAMS))
    frame = bench.grab()
    key = jax.random.fold_in(jax.random.split(jax.random.PRNGKey(3))[1], frame.frame_index)
    screen = core.sample_screen(jax.random.split(jax.random.PRNGKey(3))[0], PARAMS)
    np.testing.assert_array_equal(bench.aberration_nm, np.asarray(screen))
    obs, strehls = jax.jit(lambda k, c, a: core.observe(k, c, a, PARAMS))(key, screen, action)
    obs = np.asarray(obs)
    # the same images up to float32 rounding (the bench's compiled program, with its DM scale
    # of 1 nm, fuses differently: a few 1e-8 of the peak)
    np.testing.assert_allclose(layout.observation(frame, action, PARAMS), obs, rtol=1e-5, atol=1e-6)
    assert np.abs(obs[:512]).max() > 0.1  # images, not zeros
    # read from the same image, the Strehl ratio and the reward are exactly the simulator's
    assert layout.measured_strehl(obs, PARAMS) == float(strehls["strehl_measured"])
    step = jax.jit(lambda k, st, a: core.step(k, st, a, PARAMS))
    _, _, reward, _, _, info = step(key, core.EnvState(screen, action, np.int32(0)), action)
    assert layout.reward(float(info["strehl_measured"])) == pytest.approx(float(reward), abs=1e-7)


def test_the_bench_layout_is_the_simulators(bench):
    p = layout.bench_params(bench.describe(), episode_length=4)
    sim = PhaseDiversityEnv(n_modes=5, n_actuators=3, action_scale_nm=120.0)
    bounds = core.observation_bounds(p)
    assert p.observation_size == sim.observation_space.shape[0]
    np.testing.assert_array_equal(bounds[0], sim.observation_space.low)
    np.testing.assert_array_equal(bounds[1], sim.observation_space.high)
    assert p.resolved_action_scale_nm == 120.0  # the stroke limit by default


def test_commands_out_of_range_are_refused_in_one_line(bench):
    for bad, match in ((np.zeros(4), r"shape \(3,\)"), ([np.nan, 0, 0], "finite"),
                       ([0, 121.0, 0], r"\[-120, 120\] nm")):
        with pytest.raises(ValueError, match=match) as e:
            bench.apply(bad)
        assert "\n" not in str(e.value) and "command_nm" in str(e.value)
    with pytest.raises(ValueError, match="kind must be one of"):
        bench.inject_fault("melt")


def test_faults_on_demand():
    b = SimulatedBench(PARAMS, seed=1)
    b.inject_fault("drop")
    with pytest.raises(FrameDropped):
        b.grab()
    assert b.grab().frame_index == 1  # the dropped frame counted
    b.inject_fault("saturate")
    sat = b.grab()
    assert sat.in_focus.max() == np.float32(3.0) and np.sum(sat.in_focus == 3.0) >= 1
    assert b.grab().in_focus.max() < 3.0
    b.inject_fault("stuck", mode=1, value_nm=40.0)
    b.apply([10.0, 20.0, 30.0])
    np.testing.assert_array_equal(b.dm_nm, [10.0, 40.0, 30.0])
    b.clear_faults()
    b.apply([10.0, 20.0, 30.0])
    np.testing.assert_array_equal(b.dm_nm, [10.0, 20.0, 30.0])


def test_latency_and_frame_rate():
    b = SimulatedBench(PARAMS, seed=1, latency_s=0.3, frame_rate_hz=20.0)
    b.apply([50.0, 0.0, 0.0])
    assert b.dm_nm[0] == 0.0  # not yet
    time.sleep(0.35)
    assert b.dm_nm[0] == 50.0
    start = time.monotonic()
    frames = [b.grab() for _ in range(4)]
    assert time.monotonic() - start >= 3 / 20.0 * 0.95  # paced: 3 frame periods at least
    assert [f.exposure_s for f in frames] == [0.05] * 4


def test_messages_round_trip_and_reject_what_breaks_the_schema():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    header, arrays = messages.decode(messages.encode({"type": "step", "client": "x"}, {"a": a}))
    assert header["type"] == "step" and header["schema"] == 1
    np.testing.assert_array_equal(arrays["a"], a)
    good = messages.encode({"type": "apply"}, {"command_nm": np.zeros(3, np.float32)})
    head = json.loads(good[0])
    cases = [
        ([b"\xff not json"], "bad_request", "UTF-8 JSON object"),
        ([b"[1, 2]"], "bad_request", "must be a JSON object"),
        ([json.dumps({**head, "schema": 2}).encode(), good[1]], "schema", "schema 2 is not supported"),
        ([json.dumps({**head, "type": 3}).encode(), good[1]], "bad_request", "'type'"),
        ([good[0]], "bad_request", "lists 1 array"),
        ([good[0], good[1][:-1]], "bad_request", "needs 12 bytes"),
        ([json.dumps({**head, "arrays": [{"name": "c", "dtype": "int8", "shape": [3]}]}).encode(),
          b"abc"], "bad_request", "dtype must be one of"),
        ([json.dumps({**head, "arrays": [{"name": "c", "dtype": "float32", "shape": [-1]}]}).encode(),
          b""], "bad_request", "shape must be"),
    ]
    for frames, code, match in cases:
        with pytest.raises(messages.MessageError, match=match) as e:
            messages.decode(frames)
        assert e.value.code == code


def test_limit_command_stroke_slew_and_nan():
    last = np.array([0.0, 10.0, -10.0], np.float32)
    c, limited = limit_command([0.0, 10.0, -10.0], last, 100.0, 5.0)
    assert not limited and np.array_equal(c, last)
    c, limited = limit_command([500.0, 12.0, -100.0], last, 100.0, 5.0)
    assert limited and np.array_equal(c, [5.0, 12.0, -15.0])
    c, limited = limit_command([500.0, 0.0, -100.0], last, 100.0, None)
    assert limited and np.array_equal(c, [100.0, 0.0, -100.0])
    c, limited = limit_command([0.0, 0.0, 0.0], last, 100.0, 1.0)  # flat: always allowed
    assert np.array_equal(c, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="must be finite .* refused"):
        limit_command([0.0, np.inf, 0.0], last, 100.0, None)
    with pytest.raises(ValueError, match="slew_nm must be None or a number > 0"):
        SafetyLimits(slew_nm=0.0)


def test_check_command_accepts_float64_and_returns_float32():
    c = check_command(np.array([1.0, 2.0, 3.0]), 3, 10.0)
    assert c.dtype == np.float32
