"""The paper's two concurrent vision threads beside the control loop, deterministic in sim time.

Thread (i) acquires and pre-processes frames, thread (ii) estimates the normal (Sec. III-B);
queues connect them, so frame k+1 is pre-processed while frame k is estimated and results
come out in submission order. Each frame's latency is measured on the wall clock (from
`submit` to its result). A result is released to the control loop at simulation time
    release = capture_time + max(measured latency, configured latency)
(or capture_time + configured latency with `use_measured_latency=False`), never before the
previous frame's release (outputs stay in order).

Determinism: `poll(sim_time_s)` first waits for every frame that could be due by then
(capture_time + configured latency <= sim_time_s), so what it returns does not depend on how
fast the threads ran, as long as measured latencies stay below the configured one (the
paper's 300 ms loop is the natural setting); above it, release times follow the wall clock,
as on the robot. Frames are never dropped: `submit` blocks while `max_pending` frames are in
flight (back-pressure; the loop chooses the frame rate, e.g. the paper's 3 FPS).

Robustness: an exception in either stage becomes `VisionOutput.fallback(last)` with the
error text in the result; `close()` (or leaving the `with` block) stops both threads.
"""

import collections
import dataclasses
import queue
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from vaufic_jax.errors import Error
from vaufic_jax.vision.camera import CameraIntrinsics
from vaufic_jax.vision.types import VisionConfigError, VisionOutput

_STOP = object()


class VisionRunnerError(Error, RuntimeError):
    """The runner is closed, or a poll timed out waiting for a worker."""


@dataclasses.dataclass(frozen=True)
class DepthFrame:
    """One acquired frame: depth (H, W) m, capture time s (sim), the tool axis in the camera
    frame (point (3,), m, and unit direction (3,)), and its sequence number."""

    depth_m: Any
    capture_time_s: float
    tool_point_c: Any
    tool_axis_c: Any
    seq: int


@dataclasses.dataclass(frozen=True)
class VisionResult:
    """A finished frame. latency_s: wall clock from submit to result, s. processing_s: wall
    clock spent in the two stages, s. release_time_s: sim time at which the loop may use
    `output`, s. error: the worker's exception text, or None."""

    seq: int
    output: VisionOutput
    capture_time_s: float
    release_time_s: float
    latency_s: float
    processing_s: float
    error: str | None


class AsyncVisionRunner:
    """Two worker threads: `preprocess(frame) -> x` then `estimate(x, frame, last) -> output`.

    Use as a context manager; `submit` frames, `poll(sim_time_s)` released results.
    """

    def __init__(
        self,
        preprocess: Callable[[DepthFrame], Any],
        estimate: Callable[[Any, DepthFrame, VisionOutput], VisionOutput],
        configured_latency_s: float = 0.3,
        use_measured_latency: bool = True,
        max_pending: int = 4,
        poll_timeout_s: float = 60.0,
    ) -> None:
        if configured_latency_s < 0 or max_pending < 1 or poll_timeout_s <= 0:
            raise VisionConfigError(
                "need configured_latency_s >= 0, max_pending >= 1, poll_timeout_s > 0"
            )
        self._preprocess = preprocess
        self._estimate = estimate
        self.configured_latency_s = float(configured_latency_s)
        self.use_measured_latency = use_measured_latency
        self.poll_timeout_s = poll_timeout_s
        self._q_in: queue.Queue = queue.Queue(maxsize=max_pending)
        self._q_mid: queue.Queue = queue.Queue()
        self._cond = threading.Condition()
        self._pending: dict[int, float] = {}  # seq -> capture time, submitted and not done
        self._done: collections.deque[VisionResult] = collections.deque()
        self._submit_wall: dict[int, float] = {}
        self._seq = 0
        self._last_release = -np.inf
        self.last_output = VisionOutput.default()
        self._closed = False
        self._threads = [
            threading.Thread(target=self._run_preprocess, name="vision-acquire", daemon=True),
            threading.Thread(target=self._run_estimate, name="vision-estimate", daemon=True),
        ]
        for t in self._threads:
            t.start()

    @classmethod
    def open3d(cls, intr: CameraIntrinsics, params: Any = None, **kw: Any) -> "AsyncVisionRunner":
        """A runner of the Open3D pipeline (`pipeline_open3d`) with its two stages."""
        from vaufic_jax.vision import pipeline_open3d as po

        params = po.Open3DVisionParams() if params is None else params

        def pre(f: DepthFrame) -> Any:
            return po.preprocess(f.depth_m, intr, f.tool_point_c, params, f.tool_axis_c)

        def est(x: Any, f: DepthFrame, last: VisionOutput) -> VisionOutput:
            return po.estimate_from_cloud(x, params, last, f.capture_time_s)

        return cls(pre, est, **kw)

    # --- the control loop's side ---------------------------------------------------------
    def submit(
        self,
        depth_m: Any,
        capture_time_s: float,
        tool_point_c: Any,
        tool_axis_c: Any = (0.0, 0.0, 1.0),
    ) -> int:
        """Queue a frame (blocks while `max_pending` are in flight, at most poll_timeout_s);
        returns its seq number."""
        if self._closed:
            raise VisionRunnerError("submit on a closed AsyncVisionRunner")
        with self._cond:
            seq = self._seq
            self._seq += 1
            self._pending[seq] = float(capture_time_s)
            self._submit_wall[seq] = time.perf_counter()
        frame = DepthFrame(  # a copy: the caller may reuse its buffer
            np.array(depth_m), float(capture_time_s), tool_point_c, tool_axis_c, seq
        )
        try:
            self._q_in.put(frame, timeout=self.poll_timeout_s)
        except queue.Full:
            raise VisionRunnerError(
                f"vision workers accepted no frame within {self.poll_timeout_s} s"
            ) from None
        return seq

    def poll(self, sim_time_s: float | None = None) -> list[VisionResult]:
        """Results released by `sim_time_s`, in order (each returned once).

        With sim_time_s, first waits for every frame due by then (see module docstring);
        without, returns whatever has finished, without waiting.
        """
        with self._cond:
            if sim_time_s is not None:
                due = lambda: any(  # noqa: E731
                    c + self.configured_latency_s <= sim_time_s for c in self._pending.values()
                )
                if not self._cond.wait_for(lambda: not due(), self.poll_timeout_s):
                    raise VisionRunnerError(
                        f"vision workers did not finish within {self.poll_timeout_s} s"
                    )
            out = []
            while self._done and (sim_time_s is None or self._done[0].release_time_s <= sim_time_s):
                out.append(self._done.popleft())
            return out

    def drain(self) -> list[VisionResult]:
        """Wait for every submitted frame and return all results not yet polled."""
        with self._cond:
            if not self._cond.wait_for(lambda: not self._pending, self.poll_timeout_s):
                raise VisionRunnerError(
                    f"vision workers did not finish within {self.poll_timeout_s} s"
                )
            out = list(self._done)
            self._done.clear()
            return out

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop both threads (after the frames already queued); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q_in.put(_STOP)
        for t in self._threads:
            t.join(timeout_s)

    @property
    def alive(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def __enter__(self) -> "AsyncVisionRunner":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- workers ---------------------------------------------------------------------------
    def _run_preprocess(self) -> None:
        while True:
            frame = self._q_in.get()
            if frame is _STOP:
                self._q_mid.put(_STOP)
                return
            t0 = time.perf_counter()
            try:
                x, err = self._preprocess(frame), None
            except Exception:
                x, err = None, traceback.format_exc(limit=3)
            self._q_mid.put((frame, x, err, time.perf_counter() - t0))

    def _run_estimate(self) -> None:
        while True:
            item = self._q_mid.get()
            if item is _STOP:
                return
            frame, x, err, t_pre = item
            t0 = time.perf_counter()
            out = None
            if err is None:
                try:
                    out = self._estimate(x, frame, self.last_output)
                except Exception:
                    err = traceback.format_exc(limit=3)
            if out is None:
                out = VisionOutput.fallback(self.last_output, frame.capture_time_s)
            now = time.perf_counter()
            self._finish(frame, out, err, t_pre + (now - t0), now)

    def _finish(
        self, frame: DepthFrame, out: VisionOutput, err: str | None, processing_s: float, now: float
    ) -> None:
        with self._cond:
            latency = now - self._submit_wall.pop(frame.seq)
            delay = (
                max(latency, self.configured_latency_s)
                if self.use_measured_latency
                else (self.configured_latency_s)
            )
            release = max(frame.capture_time_s + delay, self._last_release)
            self._last_release = release
            self.last_output = out
            self._done.append(
                VisionResult(
                    frame.seq, out, frame.capture_time_s, release, latency, processing_s, err
                )
            )
            del self._pending[frame.seq]
            self._cond.notify_all()
