"""A batched evaluation into a result folder that a kill cannot corrupt and a re-run resumes.

    result = batch.evaluate_to("results/batch", BatchConfig(n=256, vision="oracle"))
    result.state     # "new", "resumed" or "done" (this run had already finished there)

The folder (`outputs.OutDir`: locked, with a run manifest) holds, while the run goes on,
DIR/chunks/chunk_NNNNN.json: the rows of each finished chunk, written atomically as it
finishes, and the manifest's progress (n_expected, n_written). A killed run is marked
partial; the same run into the same folder (same settings, gains, indices and code: rows
must be bit-identical) continues from the chunks it finished. The remaining chunks are the
original chunks (same size, same indices, same padding), so they run the same compiled
program and their rows are bit-identical to an uninterrupted run's (`running` module doc).
When every chunk is in, rows.csv, summary.json, summary.md and dist_*.png are written
(each atomically), the run is marked complete, and the chunk files go.

Several processes (`vaufic_jax.distributed`): process 0 owns the folder (lock, manifest,
chunk files, results) and sends the others the plan (the chunks left to run, or why there
is nothing to run); every process then runs those chunks together (`running`), and the
others return the rows without writing anything.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
from typing import Any

import jax
import jaxlib
import mujoco
import numpy as np

from vaufic_jax import budget, distributed, outputs

from . import reporting, running
from .config import BatchConfig

CHUNKS = "chunks"


@dataclasses.dataclass(frozen=True)
class FolderResult:
    """rows (sorted by index; None when state is "done"), summary, state, estimate."""

    rows: list[dict[str, Any]] | None
    summary: dict[str, Any]
    state: str
    estimate: budget.Estimate | None = None


def run_identity(config: BatchConfig, indices: np.ndarray | None) -> dict[str, Any]:
    """What a batch run's rows depend on: its settings (the gains' values, the chunk size
    and the devices included: another program rounds differently), its indices, the code
    (`outputs.code_version`) and the platform (device model, jax, jaxlib, mujoco, XLA flags).
    pipeline_depth changes only the overlap, not a row."""
    settings = config.to_json()
    settings.pop("pipeline_depth")
    return {
        "kind": "batch_eval",
        "settings": settings,
        "indices": None if indices is None else np.asarray(indices).tolist(),
        "code": outputs.code_version(),
        # Another device model, library or XLA flag is another program (other rounding).
        "platform": {
            "device_kinds": sorted({d.device_kind for d in config.resolved_devices()}),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "mujoco": mujoco.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        },
    }  # fmt: skip


def plan_chunks(config: BatchConfig, idx: np.ndarray) -> list[np.ndarray]:
    """The run's chunks, as `running.evaluate` cuts them: consecutive slices of the indices."""
    size = config.rounded_chunk()
    return [idx[i : i + size] for i in range(0, len(idx), size)]


def estimate(config: BatchConfig, n_envs: int) -> budget.Estimate:
    """The cost of n_envs environments of `config` (`budget.estimate`)."""
    loop = config.loop_config()
    return budget.estimate(
        n_envs=n_envs,
        chunk_size=config.rounded_chunk(),
        n_steps=loop.n_steps,
        record_every=loop.record_every,
        devices=config.resolved_devices(),
        chunks_in_flight=config.pipeline_depth,
    )


def _chunk_name(k: int) -> str:
    return f"{CHUNKS}/chunk_{k:05d}.json"


def _load_chunks(out: outputs.OutDir, chunks: list[np.ndarray]) -> dict[int, list[dict]]:
    """The rows of the chunks an earlier, stopped run of the same settings finished."""
    done: dict[int, list[dict]] = {}
    folder = out.path / CHUNKS
    if not folder.is_dir():
        return done
    for path in sorted(folder.glob("chunk_*.json")):
        doc = outputs.read_json(path, "chunk file")
        k = doc.get("chunk") if isinstance(doc, dict) else None
        rows = doc.get("rows") if isinstance(doc, dict) else None
        ok = isinstance(k, int) and 0 <= k < len(chunks) and isinstance(rows, list)
        if not ok or [r.get("index") for r in rows] != chunks[k].tolist():
            raise outputs.OutDirError(
                f"{path} does not hold chunk {k} of this run: --force to start the run over"
            )
        done[k] = rows
    return done


def evaluate_to(
    out_dir: str | pathlib.Path,
    config: BatchConfig,
    *,
    indices: np.ndarray | None = None,
    force: bool = False,
    max_hours: float = budget.DEFAULT_MAX_HOURS,
    cache: running.ProgramCache | None = None,
    progress: bool = True,
    on_start: Any = None,
) -> FolderResult:
    """`running.evaluate` into `out_dir` (module doc): resumable, locked, atomic.

    Raises before compiling: BatchConfigError (settings), budget.BudgetError (the run cannot
    fit the memory or max_hours; checked before the folder is touched), outputs.OutDirError
    (the folder is in use or holds another run; force replaces it). on_start(state,
    estimate, n_done) is called once the folder is claimed and before anything compiles
    (the CLI prints from it)."""
    config.validate()
    idx = running.check_indices(indices, config.n)
    chunks = plan_chunks(config, idx)
    device = config.resolved_devices()[0]
    budget.check(estimate(config, len(idx)), device=device, max_hours=max_hours)
    if distributed.process_count() > 1:
        if distributed.process_index() != 0:
            res = _follow(config, idx, chunks, cache=cache)
            distributed.exchange(b"", what="folder written")  # leave with process 0
            return res
        send = _PlanSender()
        try:
            res = _write(out_dir, config, idx, indices, chunks, force, cache, progress,
                         on_start, send_plan=send)  # fmt: skip
        except BaseException as e:
            if not send.sent:  # the others wait for the plan: tell them why there is none
                send(error=f"{type(e).__name__}: {e}")
            raise
        # The others wait here, not at the runtime's shutdown barrier (whose calls time out
        # while this process writes rows.csv and the plots on a loaded machine).
        distributed.exchange(b"written", what="folder written")
        return res
    return _write(out_dir, config, idx, indices, chunks, force, cache, progress, on_start)


class _PlanSender:
    """Process 0's side of a multi-process run's plan, sent once: the chunks to run, the
    finished run's summary, or the error that stopped it before anything ran."""

    def __init__(self) -> None:
        self.sent = False

    def __call__(self, **plan: Any) -> None:
        self.sent = True
        distributed.exchange(outputs.dumps(plan, indent=0).encode(), what="the run's plan")


def _follow(config: BatchConfig, idx, chunks, *, cache) -> FolderResult:
    """A process other than 0: run the chunks of process 0's plan, write nothing."""
    plan = json.loads(distributed.exchange(b"", what="the run's plan")[0])
    if plan.get("error"):
        raise distributed.DistributedError(f"process 0 stopped the run: {plan['error']}")
    if plan.get("done"):
        return FolderResult(None, plan["summary"], "done")
    todo = plan["todo"]
    state = "resumed" if len(todo) < len(chunks) else "new"
    if not todo:
        return FolderResult(None, {}, state)
    rows, summary = running.evaluate(
        config, indices=np.concatenate([chunks[k] for k in todo]), cache=cache, progress=False
    )
    return FolderResult(rows, summary, state)  # the rows this run computed (all processes')


def _write(
    out_dir, config, idx, indices, chunks, force, cache, progress, on_start, send_plan=None
) -> FolderResult:
    """`evaluate_to` in this process (or as process 0 of several: send_plan)."""
    with outputs.OutDir(out_dir, run=run_identity(config, indices), force=force) as out:
        if out.state == "done":
            shutil.rmtree(out.path / CHUNKS, ignore_errors=True)  # a kill before they went
            summary = outputs.read_json(out.path / "summary.json", "summary")
            if send_plan is not None:
                send_plan(done=True, summary=summary)
            return FolderResult(None, summary, "done")
        done = _load_chunks(out, chunks) if out.state == "resume" else {}
        todo = [k for k in range(len(chunks)) if k not in done]
        if send_plan is not None:
            send_plan(todo=todo)
        est = estimate(config, sum(len(chunks[k]) for k in todo)) if todo else None
        n_done = sum(len(r) for r in done.values())
        out.progress(n_expected=len(idx), n_written=n_done, n_chunks=len(chunks))
        if on_start is not None:
            on_start("resumed" if done else "new", est, n_done)
        first = {int(chunks[k][0]): k for k in todo}
        timing: dict[str, Any] = {}

        def write_chunk(rows: list[dict[str, Any]]) -> None:
            k = first[rows[0]["index"]]
            assert [r["index"] for r in rows] == chunks[k].tolist(), "chunks out of plan"
            out.write_text(_chunk_name(k), outputs.dumps({"chunk": k, "rows": rows}))
            done[k] = rows
            out.progress(n_written=sum(len(r) for r in done.values()))

        if todo:
            _, part = running.evaluate(
                config, indices=np.concatenate([chunks[k] for k in todo]), cache=cache,
                progress=progress, on_rows=write_chunk,
            )  # fmt: skip
            timing = part["timing"]
        rows = sorted((r for k in sorted(done) for r in done[k]), key=lambda r: r["index"])
        timing["n_rows_resumed"] = n_done
        settings = config.to_json()
        if indices is not None:
            settings["indices"] = idx.tolist()
        summary = reporting.summarize(rows, settings=settings, timing=timing)
        with out.target("rows.csv") as tmp:
            reporting.write_rows_csv(rows, tmp)
        out.write_json("summary.json", summary)
        out.write_text("summary.md", reporting.per_kind_table(summary) + "\n")
        for name in reporting.DIST_FILES:  # named before they are written
            out.file(name)
        reporting.plot_distributions(rows, out.path)
        out.complete(n_written=len(rows))
        shutil.rmtree(out.path / CHUNKS, ignore_errors=True)
        return FolderResult(rows, summary, "resumed" if n_done else "new", est)
