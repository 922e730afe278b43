"""Running a batched evaluation: chunks, sharding, compiled programs, host/device overlap.

Two programs, compiled ahead of time (both at once, in two threads) and kept in a
`ProgramCache` (an object the caller owns; no module globals), and kept whole in the JAX
compile cache's folder when that is on (`compile_cache.compile_lowered_whole`): a later
process running the same batch loads them without tracing or lowering:
    prepare(seed, indices (c,)) -> EnvBatch              environments.make_envs
    run(params, observer, limits, envs) -> {name: (c,)}   rollout + checks.device_row
Neither leaves the device in between: the trajectories (c x n_rec x ~66 floats) live only
inside `run`, and what comes back per chunk is its rows' few hundred bytes per environment.

Chunks: the indices are cut into chunks of `chunk_size` (the last one padded with copies of
its last index, so there is one compile; padding rows are dropped). Each chunk's leading axis
is sharded over a 1-D `jax.sharding.Mesh` of the devices (`NamedSharding(P("batch"))`), so
the same code runs on one device, on virtual CPU devices (one per core by default:
`vaufic_jax._xla_flags`) and on several GPUs.

Several processes (`vaufic_jax.distributed`): every process cuts the same chunks and runs
every N-th one (process p: chunks p, p + N, ...) on its own devices (`config.resolved_devices`
is then the process's local devices); after each round of N chunks the rows are exchanged
through the runtime's key-value store (host memory, no device collective), so every process
returns every row, in chunk order. A chunk's program is the one a single process with those
devices runs, so the rows are the same bit for bit as one process's with as many devices per
process. No process waits on another's devices: hosts of different speeds only wait for
each other's rows at the end of each round.

Overlap: one dispatch thread calls prepare and run for chunk after chunk (on GPU a call
blocks while it runs, the MJX solver's while loops wait on the device; on CPU it returns at
once), a waiter thread notes when each chunk is ready, and the calling thread turns ready
chunks into rows. At most `pipeline_depth` chunks are dispatched and not yet collected, so
while chunk k runs, chunk k + 1 is already queued behind it and chunk k - 1's rows are being
built: the device does not wait for the host (`timing["device_idle_s"]` measures it).

Determinism: one compiled program (same chunk size and devices) gives bit-identical rows run
to run, with or without a failing neighbour, with or without padding. Another chunk size or
device count is another XLA program whose float32 rounding differs by an ulp from the first
step; the contact dynamics amplify it (measured: ~6e-4 relative on the metrics after 0.3 s),
so rows then agree to float tolerance, not bit for bit.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import json
import time
from collections.abc import Callable, Hashable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from mujoco import mjx

from vaufic_jax import compile_cache, distributed, outputs, robot, rollout, sensing
from vaufic_jax.policy import paper_policy

from . import checks, environments, reporting
from .config import BatchConfig, BatchConfigError

BATCH_AXIS = "batch"


class ProgramCache:
    """Compiled programs of batched evaluation, keyed by everything they depend on (settings,
    devices, chunk size, the arguments' shapes, the MJX model's and the policy's digests),
    and the one MJX model every scene shares. Pass the same cache to several `evaluate`
    calls to compile once; `evaluate` makes a fresh one when given none.

    keep_whole: a program is also kept whole in the JAX compile cache's folder when that is
    on (`compile_cache.compile_lowered_whole`, under `file_key(key)` and the package's
    fingerprint), so another process with the same settings loads it without tracing or
    lowering. A key without a stable text form, several processes (`vaufic_jax.distributed`),
    or any failure to read or write the file: the plain compile. `how[key]` says which
    ("compiled" or "loaded")."""

    def __init__(self, *, keep_whole: bool = True) -> None:
        self._programs: dict[Hashable, jax.stages.Compiled] = {}
        self._model: mjx.Model | None = None
        self._model_digest: str | None = None
        self.keep_whole = keep_whole
        self.how: dict[Hashable, str] = {}

    def model(self) -> mjx.Model:
        """The MJX model of the wiping scene (its height field is replaced per scene)."""
        if self._model is None:
            self._model = rollout.put_model(robot.load_model())
        return self._model

    def model_digest(self) -> str:
        """`compile_cache.array_digest` of `model()` (the programs close over it)."""
        if self._model_digest is None:
            self._model_digest = compile_cache.array_digest(self.model())
        return self._model_digest

    def get(self, key: Hashable, lower: Callable[[], Any]) -> tuple[jax.stages.Compiled, float]:
        """(compiled program, compile seconds: 0 when cached, the load's when loaded whole);
        lower() -> jax Lowered. key must name everything the program depends on that is not
        in the package's source (settings, devices, shapes, closed-over arrays' digests)."""
        if key in self._programs:
            return self._programs[key], 0.0
        t0 = time.perf_counter()
        text = file_key(key) if self.keep_whole else None
        compiled, how = compile_cache.compile_lowered_whole(
            lower, text, folder=None if text is not None else ""
        )
        self._programs[key] = compiled
        self.how[key] = how
        return compiled, time.perf_counter() - t0

    def __len__(self) -> int:
        return len(self._programs)


def file_key(key: Hashable) -> str | None:
    """The stable text form of a `ProgramCache` key (`compile_cache.stable_text`), the name
    of its program's file; None (keep nothing) when it has none (a user's surface type with
    a function in its static data), or when this is one of several processes."""
    if jax.process_count() > 1:
        return None
    try:
        return compile_cache.stable_text(("vaufic_jax.batch.ProgramCache", key))
    except compile_cache.UnstableKey:
        return None


def shardings(devices: tuple[jax.Device, ...]) -> tuple[NamedSharding, NamedSharding]:
    """(batch sharding: leading axis over the devices, replicated sharding)."""
    mesh = Mesh(np.asarray(devices), (BATCH_AXIS,))
    return NamedSharding(mesh, P(BATCH_AXIS)), NamedSharding(mesh, P())


def _prepare_program(cache: ProgramCache, config: BatchConfig, size: int):
    devices = config.resolved_devices()
    args = (jax.ShapeDtypeStruct((), jnp.uint32), jax.ShapeDtypeStruct((size,), jnp.int32))
    key = ("prepare", tuple(config.kinds), config.stratify, config.start_jitter,
           config.resample_attempts, config.contact, config.smooth_contact, devices, size,
           args, cache.model_digest())  # fmt: skip
    m = cache.model()
    batch, repl = shardings(devices)

    def prepare(seed, indices):
        return environments.make_envs(
            m, seed, indices, kinds=tuple(config.kinds), stratify=config.stratify,
            start_jitter=config.start_jitter, resample_attempts=config.resample_attempts,
            contact=config.contact,
            smooth_contact=config.smooth_contact,
        )  # fmt: skip

    fn = jax.jit(prepare, in_shardings=(repl, batch), out_shardings=batch)
    return key, lambda: fn.lower(*args)


def _prepared_envs(cache: ProgramCache, config: BatchConfig, size: int):
    """(form, shapes()) of the environments that the prepare program makes, for the run
    program's key and its lowering. The form is in the key because a user's surface
    (FunctionSurface, GridSurface) is another program than the built-in Surface prepared
    environments carry. Theirs are fixed by the package's source (in every kept program's
    key) and the contact settings, so a kept program loads without tracing them (~5 s on 2
    cores: docs/performance.md, "Compile time"). The kinds and the start jitter change no
    shape and stay out, so one program serves every kind (`tests/repo/test_compile_whole.py`)."""
    form = ("prepared", config.contact, config.smooth_contact)

    def shapes():
        return jax.eval_shape(
            lambda: environments.make_envs(
                cache.model(), jnp.uint32(0), jnp.zeros(size, jnp.int32),
                kinds=tuple(config.kinds), start_jitter=config.start_jitter,
                contact=config.contact, smooth_contact=config.smooth_contact,
            )
        )  # fmt: skip

    return form, shapes


def _run_program(
    cache: ProgramCache, config: BatchConfig, size: int, env_form, env_shapes, arg_shapes
):
    """(key, lower) of the run program. env_form: what fixes the environments' shapes in the
    key; env_shapes() -> their ShapeDtypeStructs, called only when the program is lowered."""
    devices = config.resolved_devices()
    loop = config.loop_config()
    policy = paper_policy()
    key = ("run", loop, devices, size, env_form, jax.tree.structure(arg_shapes),
           tuple(jax.tree.leaves(arg_shapes)), cache.model_digest(),
           compile_cache.array_digest(policy))  # fmt: skip
    m = cache.model()
    batch, repl = shardings(devices)

    def one(params, observer, lim, env):
        scene = rollout.Scene(surface=env.surface, q0=env.q0, observer=observer)
        traj = rollout.rollout(params, scene, policy, env.key, model=m, config=loop)
        return checks.device_row(traj, lim)

    fn = jax.jit(
        jax.vmap(one, in_axes=(None, None, None, 0)),
        in_shardings=(repl, repl, repl, batch),
        out_shardings=batch,
    )
    return key, lambda: fn.lower(*arg_shapes, env_shapes())


def _shapes(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), tree)


@dataclasses.dataclass
class _Chunk:
    number: int
    indices: np.ndarray  # (count,) the environments it evaluates (before padding)
    inputs: Any  # what `dispatch` needs for it
    t_dispatch: float = 0.0
    t_dispatched: float = 0.0
    t_ready: float = 0.0
    prepare_call_s: float = 0.0  # how long the prepare call held the dispatch thread
    run_call_s: float = 0.0  # and the run call (on GPU: about their device times)


def _pad(a: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([a, np.repeat(a[-1:], size - len(a), axis=0)]) if len(a) < size else a


class _Programs:
    """The compiled prepare/run pair and their replicated arguments for one config."""

    def __init__(
        self, config: BatchConfig, cache: ProgramCache, *, prepare: bool, env_shapes: Any = None
    ) -> None:
        self.config = config
        self.size = config.rounded_chunk()
        self.devices = config.resolved_devices()
        self.batch_sh, repl = shardings(self.devices)
        params = config.controller_params()
        observer = sensing.observer_params(noise_std_nm=config.observer_noise_nm)
        lim = checks.limits(config.criteria, params)
        self.args = jax.device_put((params, observer, lim), repl)
        t0 = time.perf_counter()
        prep_key, prep_lower = _prepare_program(cache, config, self.size)
        if env_shapes is None:
            env_form, lazy_env_shapes = _prepared_envs(cache, config, self.size)
        else:  # given environments (`evaluate_envs`): their shapes are at hand
            env_form = (jax.tree.structure(env_shapes), tuple(jax.tree.leaves(env_shapes)))

            def lazy_env_shapes():
                return env_shapes

        run_key, run_lower = _run_program(
            cache, config, self.size, env_form, lazy_env_shapes, _shapes(self.args)
        )
        jobs = {"run": (run_key, run_lower)}
        if prepare:
            jobs["prepare"] = (prep_key, prep_lower)
        with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
            futs = {k: pool.submit(cache.get, *v) for k, v in jobs.items()}
            done = {k: f.result() for k, f in futs.items()}
        self.run = done["run"][0]
        self.prepare = done["prepare"][0] if prepare else None
        self.compile_s = {f"compile_{k}_s": v[1] for k, v in done.items()}
        self.compile_wall_s = time.perf_counter() - t0 if any(v[1] for v in done.values()) else 0.0


def _pipeline(
    programs: _Programs,
    chunks: list[_Chunk],
    dispatch: Callable[[_Chunk], tuple[Any, Any]],
    *,
    total: int,
    progress: bool,
    on_rows: Callable[[list[dict[str, Any]]], None] | None,
    rounds: int | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Dispatch chunks on one thread, wait for them on another, build rows here (module doc).
    rounds (several processes): the run's chunk rounds; chunks are then this process's, one
    per round from the first, and each round's rows are exchanged with the other processes."""
    from tqdm import tqdm

    cfg = programs.config
    n_steps = cfg.loop_config().n_steps
    depth = cfg.pipeline_depth
    bar = tqdm(total=total, unit="env", disable=not progress,
               desc=f"batch ({cfg.vision}, {len(programs.devices)} dev)")  # fmt: skip
    rows: list[dict[str, Any]] = []
    timing = {"host_rows_s": 0.0, "n_chunks": len(chunks), "n_chunks_crashed": 0,
              "n_padded": 0}  # fmt: skip
    if rounds is not None:  # time in the row exchanges (waiting for the others' rows)
        timing["exchange_s"] = 0.0

    def dispatch_timed(ch: _Chunk):
        ch.t_dispatch = time.perf_counter()
        out = dispatch(ch)
        ch.t_dispatched = time.perf_counter()
        return out

    def wait(fut):
        out = jax.block_until_ready(fut.result())
        return out, time.perf_counter()

    inflight: collections.deque = collections.deque()
    if rounds is not None:
        # Start together: each process's setup before the loop (tracing the environments'
        # shapes, the cached programs) takes its own time, and a process that starts later
        # finishes later: every process would wait for it at the last round (measured: 0.5
        # to 1.1 s of a 2.3 s loop, 2 processes on 2 cores). Bounded like every exchange.
        distributed.exchange(b"", what="start of the loop")
    t_loop = time.perf_counter()
    timing["loop_start_unix_s"] = time.time()  # to line several processes' loops up
    with (
        concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="batch-dispatch") as dpool,
        concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="batch-wait") as wpool,
    ):

        def collect() -> None:
            ch, wfut = inflight.popleft()
            try:
                out, ch.t_ready = wfut.result()
                envs_np, out_np = jax.device_get(out)
                t0 = time.perf_counter()
                new = reporting.chunk_rows(envs_np, out_np, len(ch.indices), cfg)
            except Exception as e:  # a crashed chunk: its environments become flagged rows
                ch.t_ready = time.perf_counter()
                timing["n_chunks_crashed"] += 1
                t0 = time.perf_counter()
                new = reporting.crashed_rows(ch.indices, cfg, f"{type(e).__name__}: {e}")
            timing["host_rows_s"] += time.perf_counter() - t0
            deliver(new)

        def deliver(new: list[dict[str, Any]]) -> None:
            parts = [new]
            if rounds is not None:  # every process's chunk of this round, in chunk order
                t0 = time.perf_counter()
                got = distributed.exchange(outputs.dumps(new, indent=0).encode(),
                                           what="rows of its chunk")  # fmt: skip
                timing["exchange_s"] += time.perf_counter() - t0
                parts = [json.loads(p) for p in got]
            for part in parts:
                if not part:
                    continue
                rows.extend(part)
                if on_rows is not None:
                    on_rows(part)
                bar.update(len(part))

        for ch in chunks:
            timing["n_padded"] += programs.size - len(ch.indices)
            dfut = dpool.submit(dispatch_timed, ch)
            inflight.append((ch, wpool.submit(wait, dfut)))
            if len(inflight) >= depth:
                collect()
        while inflight:
            collect()
        for _ in range(len(chunks), rounds or 0):  # rounds where this process has no chunk
            deliver([])
    bar.close()
    run_s = time.perf_counter() - t_loop

    # Device busy time: chunk k runs from when it was dispatched or chunk k - 1 was ready,
    # whichever is later, until it is ready; a gap between the two is the device idle.
    busy = idle = 0.0
    prev_ready = None
    for ch in chunks:
        start = ch.t_dispatch if prev_ready is None else max(ch.t_dispatch, prev_ready)
        if prev_ready is not None:
            idle += max(0.0, ch.t_dispatch - prev_ready)
        busy += max(0.0, ch.t_ready - start)
        prev_ready = ch.t_ready
    n_run = sum(not r["setup_failed"] and not r["chunk_crashed"] for r in rows)
    computed = len(chunks) * programs.size * n_steps  # padding and setup failures included
    if rounds is not None:
        timing.update(processes=distributed.process_count(),
                      process_index=distributed.process_index())  # fmt: skip
    rows.sort(key=lambda r: r["index"])
    timing.update(
        run_s=run_s,
        device_busy_s=busy,
        device_idle_s=idle,
        # How long the calls held the dispatch thread: on GPU (the MJX solver's while loops
        # wait on the device) about the device time of preparation and of the rollouts; on
        # CPU (asynchronous dispatch) about zero.
        prepare_call_s=sum(ch.prepare_call_s for ch in chunks),
        run_call_s=sum(ch.run_call_s for ch in chunks),
        n_steps=n_steps,
        chunk_size=programs.size,
        devices=[str(d) for d in programs.devices],
        env_steps=n_run * n_steps,
        computed_env_steps=computed,
        # End to end: useful env-steps over the wall time of the loop (compile excluded, all
        # host work, preparation and metrics included; every process's rows).
        env_steps_per_s=n_run * n_steps / run_s if n_run and run_s > 0 else None,
        device_env_steps_per_s=computed / busy if busy > 0 else None,
    )
    if timing["env_steps_per_s"] and timing["device_env_steps_per_s"]:
        timing["end_to_end_fraction"] = timing["env_steps_per_s"] / timing["device_env_steps_per_s"]
    return rows, timing


def _mine(chunks: list[_Chunk]) -> tuple[list[_Chunk], int | None]:
    """(this process's chunks: every N-th from its rank, the number of rounds) when this is
    one of N > 1 processes (module doc); (chunks, None) for one process."""
    n = distributed.process_count()
    if n == 1:
        return chunks, None
    return chunks[distributed.process_index() :: n], -(-len(chunks) // n)


def check_indices(indices, n: int | None) -> np.ndarray:
    """indices (None: 0 .. n - 1) as int32, checked: 1-D, non-empty, distinct, in [0, 2**31)."""
    idx = np.arange(n) if indices is None else np.asarray(indices)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise BatchConfigError(f"indices must be a non-empty 1-D integer array, got {indices!r}")
    if idx.min() < 0 or idx.max() >= 2**31 or len(np.unique(idx)) != idx.size:
        raise BatchConfigError("indices must be distinct and in [0, 2**31)")
    return idx.astype(np.int32)


def evaluate(
    config: BatchConfig,
    *,
    indices: np.ndarray | None = None,
    cache: ProgramCache | None = None,
    progress: bool = True,
    on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Evaluate the loop on environments 0 .. config.n - 1 of config.seed (or `indices`):
    (rows sorted by index, summary). Environments are prepared on the device, chunk by chunk,
    overlapped with the rollouts (module doc). on_rows(rows) is called as each chunk's rows
    are ready (to write them as they come). Raises BatchConfigError before compiling."""
    t0 = time.perf_counter()
    config.validate()
    idx = check_indices(indices, config.n)
    cache = ProgramCache() if cache is None else cache
    programs = _Programs(config, cache, prepare=True)
    size = programs.size
    seed = jax.device_put(jnp.uint32(config.seed), shardings(programs.devices)[1])
    chunks = [
        _Chunk(k, idx[i : i + size], _pad(idx[i : i + size], size))
        for k, i in enumerate(range(0, len(idx), size))
    ]
    chunks, rounds = _mine(chunks)

    def dispatch(ch: _Chunk):
        t0 = time.perf_counter()
        envs = programs.prepare(seed, jax.device_put(ch.inputs, programs.batch_sh))
        t1 = time.perf_counter()
        out = programs.run(*programs.args, envs)
        ch.prepare_call_s, ch.run_call_s = t1 - t0, time.perf_counter() - t1
        return envs, out

    rows, timing = _pipeline(
        programs, chunks, dispatch, total=len(idx), progress=progress, on_rows=on_rows,
        rounds=rounds,
    )  # fmt: skip
    timing.update(programs.compile_s, compile_wall_s=programs.compile_wall_s)
    timing["wall_s"] = time.perf_counter() - t0
    settings = config.to_json()
    if indices is not None:
        settings["indices"] = [int(i) for i in idx]
    return rows, reporting.summarize(rows, settings=settings, timing=timing)


def evaluate_envs(
    envs: environments.EnvBatch,
    config: BatchConfig,
    *,
    cache: ProgramCache | None = None,
    progress: bool = True,
    on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """`evaluate` on given environments (e.g. `environments.envs_from_surfaces`, whose
    surfaces may be a user's: `FunctionSurface`, `GridSurface`): the same run program (for
    a user's surface, one of its own), chunks and rows; config.n, seed, kinds and jitter are
    not used."""
    t0 = time.perf_counter()
    config.validate()
    host = jax.device_get(envs)
    idx = check_indices(np.asarray(host.index), None)
    cache = ProgramCache() if cache is None else cache
    size = config.rounded_chunk()
    env_shapes = _shapes(jax.tree.map(lambda a: _pad(np.asarray(a)[:size], size), host))
    programs = _Programs(config, cache, prepare=False, env_shapes=env_shapes)
    chunks = []
    for k, i in enumerate(range(0, len(idx), size)):
        part = jax.tree.map(lambda a, i=i: _pad(np.asarray(a)[i : i + size], size), host)
        chunks.append(_Chunk(k, idx[i : i + size], part))
    chunks, rounds = _mine(chunks)

    def dispatch(ch: _Chunk):
        e = jax.device_put(ch.inputs, programs.batch_sh)
        t0 = time.perf_counter()
        out = programs.run(*programs.args, e)
        ch.run_call_s = time.perf_counter() - t0
        return e, out

    rows, timing = _pipeline(
        programs, chunks, dispatch, total=len(idx), progress=progress, on_rows=on_rows,
        rounds=rounds,
    )  # fmt: skip
    timing.update(programs.compile_s, compile_wall_s=programs.compile_wall_s)
    timing["wall_s"] = time.perf_counter() - t0
    return rows, reporting.summarize(rows, settings=config.to_json(), timing=timing)
