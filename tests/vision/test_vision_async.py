"""The two-thread vision runner: order, measured latencies, release times in sim time,
worker exceptions as fallbacks, clean shutdown; the Open3D pipeline inside it."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import threading

import numpy as np
import pytest

from vaufic_jax.vision import async_vision as av
from vaufic_jax.vision import camera as cam
from vaufic_jax.vision import pipeline_open3d as po
from vaufic_jax.vision.types import VisionOutput

CONFIGURED_LATENCY_S = 0.3  # the paper's 300 ms vision loop
FRAME_DT_S = 1.0 / 3.0  # the paper's 3 FPS


def _tagged_output(k: float, t: float) -> VisionOutput:
    """A valid output whose l_s carries the frame's tag k."""
    return VisionOutput.default(t).replace(l_s=np.float32(k), valid=np.float32(1.0))


class _Stages:
    """Deterministic stages: pre returns the tag in the depth image; est fails on tag 2 and
    blocks frame 3 until released (so the test controls the wall-clock order)."""

    def __init__(self) -> None:
        self.release_3 = threading.Event()
        self.threads: set[str] = set()

    def pre(self, f: av.DepthFrame) -> float:
        self.threads.add(threading.current_thread().name)
        return float(f.depth_m.flat[0])

    def est(self, tag: float, f: av.DepthFrame, last: VisionOutput) -> VisionOutput:
        self.threads.add(threading.current_thread().name)
        if tag == 2:
            raise RuntimeError("simulated failure in the estimator")
        if tag == 3:
            assert self.release_3.wait(10.0)
        return _tagged_output(tag, f.capture_time_s)


def test_results_in_order_with_latencies_fallbacks_and_release_times():
    st = _Stages()
    with av.AsyncVisionRunner(st.pre, st.est, configured_latency_s=CONFIGURED_LATENCY_S) as run:
        for k in range(5):
            run.submit(np.full((4, 4), float(k)), k * FRAME_DT_S, np.zeros(3))
        # Frames 0-2 are due by 2 * dt + 0.3 s; frame 3 is still blocked, so it is not polled.
        early = run.poll(2 * FRAME_DT_S + CONFIGURED_LATENCY_S)
        assert [r.seq for r in early] == [0, 1, 2]
        st.release_3.set()
        late = run.drain()
    res = early + late
    assert not run.alive
    assert [r.seq for r in res] == [0, 1, 2, 3, 4]
    assert {"vision-acquire", "vision-estimate"} <= st.threads
    for r in res:
        assert r.latency_s > 0 and r.processing_s > 0 and r.latency_s >= r.processing_s
        assert r.release_time_s >= r.capture_time_s + max(r.latency_s, CONFIGURED_LATENCY_S) - 1e-9
    rel = [r.release_time_s for r in res]
    assert rel == sorted(rel)
    # Frame 2 failed: a fallback repeating frame 1's output, with the error text.
    assert "simulated failure" in res[2].error and float(res[2].output.valid) == 0.0
    assert float(res[2].output.l_s) == 1.0 and float(res[2].output.capture_time_s) == np.float32(
        2 * FRAME_DT_S
    )
    assert all(r.error is None for i, r in enumerate(res) if i != 2)
    assert [float(r.output.l_s) for r in res] == [0.0, 1.0, 1.0, 3.0, 4.0]


def test_poll_is_deterministic_in_sim_time():
    """Fast workers: what poll(t) returns depends only on sim time (release = capture + 0.3 s)."""
    st = _Stages()
    st.release_3.set()
    seen = []
    with av.AsyncVisionRunner(
        st.pre, lambda x, f, last: _tagged_output(x, f.capture_time_s)
    ) as run:
        for k in range(4):
            run.submit(np.full((2, 2), float(k)), k * FRAME_DT_S, np.zeros(3))
        for t in np.arange(0.0, 2.0, 0.1):
            seen.append([r.seq for r in run.poll(float(t))])
    expect = [
        [k for k in range(4) if t - 0.1 < k * FRAME_DT_S + CONFIGURED_LATENCY_S <= t]
        for t in np.arange(0.0, 2.0, 0.1)
    ]
    assert seen == expect


def test_close_stops_threads_and_refuses_new_frames():
    run = av.AsyncVisionRunner(lambda f: f, lambda x, f, last: last)
    assert run.alive
    run.close()
    run.close()  # idempotent
    assert not run.alive
    with pytest.raises(av.VisionRunnerError):
        run.submit(np.zeros((2, 2)), 0.0, np.zeros(3))


def test_preprocess_exceptions_become_fallbacks():
    def bad_pre(f):
        raise ValueError("camera unplugged")

    with av.AsyncVisionRunner(bad_pre, lambda x, f, last: last) as run:
        run.submit(np.zeros((2, 2)), 0.5, np.zeros(3))
        (r,) = run.drain()
    assert "camera unplugged" in r.error
    assert float(r.output.valid) == 0.0 and float(r.output.capture_time_s) == 0.5
    np.testing.assert_allclose(r.output.n_s_c, [0.0, 0.0, 1.0])


def test_open3d_pipeline_in_the_runner():
    intr = cam.CameraIntrinsics.preset("64x48")
    plane = np.full(intr.shape, 0.15, np.float32)
    tool = np.array([0.0, 0.0, 0.15])
    with av.AsyncVisionRunner.open3d(intr, configured_latency_s=0.3) as run:
        run.submit(plane, 0.0, tool)
        run.submit(np.zeros(intr.shape, np.float32), 1.0 / 3.0, tool)  # empty frame
        res = run.drain()
    direct = po.estimate_open3d(plane, intr, tool)
    assert float(res[0].output.valid) == 1.0 and float(res[1].output.valid) == 0.0
    # The same numpy / Open3D code on the same frame in a thread: float32 outputs of a float64
    # computation, equal to within their rounding (6e-8 of unit vectors)
    for a, b in zip(vars(res[0].output).values(), vars(direct).values()):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    np.testing.assert_allclose(res[1].output.n_s_c, res[0].output.n_s_c)
