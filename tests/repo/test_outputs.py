"""Result folders (vaufic_jax.outputs): atomic files, the lock between processes, stale locks,
the run manifest's states (new, resume, done), refusals that name what differs, --force."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from vaufic_jax import outputs

RUN = {"kind": "test", "n": 32, "seed": 0}

# A second process that takes the folder and holds it until told (its stdin closes).
_HOLDER = """
import sys
from vaufic_jax import outputs
with outputs.OutDir(sys.argv[1], run={"kind": "test", "n": 48, "seed": 7}) as out:
    out.write_text("rows.csv", "seed 7\\n")
    print("held", flush=True)
    sys.stdin.read()
"""


def _holder(folder: pathlib.Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(folder)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "summary.json"
    outputs.write_atomic(path, "old")
    with pytest.raises(RuntimeError), outputs.atomic_target(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left
    with outputs.atomic_target(path) as tmp:
        assert tmp.suffix == ".json" and tmp.parent == tmp_path
        tmp.write_text("new")
    assert path.read_text() == "new"


def test_a_second_process_is_refused_while_the_first_holds_the_folder(tmp_path):
    folder = tmp_path / "out"
    proc = _holder(folder)
    try:
        with pytest.raises(outputs.OutDirBusyError, match=rf"in use by pid {proc.pid} on "):
            with outputs.OutDir(folder, run=RUN):
                pass
        with pytest.raises(outputs.OutDirBusyError):  # force does not break a live lock
            with outputs.OutDir(folder, run=RUN, force=True):
                pass
    finally:
        proc.communicate("")
    assert proc.returncode == 0
    assert (folder / "rows.csv").read_text() == "seed 7\n"  # the first run's file intact
    assert not (folder / outputs.LOCK).exists()


def test_a_killed_owners_lock_is_reported_stale_and_taken_over(tmp_path):
    folder = tmp_path / "out"
    proc = _holder(folder)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (folder / outputs.LOCK).exists()  # left behind
    doc = json.loads((folder / outputs.MANIFEST).read_text())
    assert doc["status"] == "running"  # it never said it stopped
    with pytest.warns(outputs.StaleLockWarning, match=rf"stale lock of pid {proc.pid}"):
        with pytest.raises(outputs.OutDirConflictError, match=r"seed: 7 \(saved\) vs 0 \(now\)"):
            with outputs.OutDir(folder, run=RUN):
                pass
    assert not (folder / outputs.LOCK).exists()  # the refused process released it
    with outputs.OutDir(folder, run={"kind": "test", "n": 48, "seed": 7}) as out:
        assert out.state == "resume"  # the same run, not finished


def test_states_new_resume_done_and_force(tmp_path):
    folder = tmp_path / "out"
    with outputs.OutDir(folder, run=RUN) as out:
        assert out.state == "new"
        out.write_json("summary.json", {"x": 1})
        out.progress(n_expected=4, n_written=2)
    doc = json.loads((folder / outputs.MANIFEST).read_text())
    assert doc["status"] == "partial" and doc["progress"] == {"n_expected": 4, "n_written": 2}
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["provenance"]["command"] and "commit" in summary["provenance"]
    with outputs.OutDir(folder, run=RUN) as out:
        assert out.state == "resume" and out.manifest["progress"]["n_written"] == 2
        out.complete(n_written=4)
    with outputs.OutDir(folder, run=RUN) as out:
        assert out.state == "done"
    assert json.loads((folder / outputs.MANIFEST).read_text())["status"] == "complete"
    (folder / "notes.txt").write_text("mine")  # a file of the user's, not an output
    with outputs.OutDir(folder, run={**RUN, "n": 48}, force=True) as out:
        assert out.state == "new"
    assert not (folder / "summary.json").exists()  # the earlier run's outputs are gone
    assert (folder / "notes.txt").read_text() == "mine"


def test_another_run_or_foreign_files_are_refused_with_what_differs(tmp_path):
    folder = tmp_path / "out"
    with outputs.OutDir(folder, run=RUN) as out:
        out.write_text("rows.csv", "a\n")
        out.complete()
    with pytest.raises(outputs.OutDirConflictError) as e:
        with outputs.OutDir(folder, run={**RUN, "n": 48, "seed": 7}):
            pass
    msg = str(e.value)
    assert "n: 32 (saved) vs 48 (now); seed: 0 (saved) vs 7 (now)" in msg and "--force" in msg
    assert (folder / "rows.csv").read_text() == "a\n"  # refused before touching anything
    other = tmp_path / "other"
    other.mkdir()
    (other / "data.csv").write_text("x")
    with pytest.raises(outputs.OutDirConflictError, match=r"not empty \(data.csv\)"):
        with outputs.OutDir(other, run=RUN):
            pass
    (tmp_path / "file").write_text("x")
    with pytest.raises(outputs.OutDirConflictError, match="is a file"):
        with outputs.OutDir(tmp_path / "file", run=RUN):
            pass


def test_interrupt_marks_the_run_partial_and_says_what_to_do(tmp_path, capsys):
    folder = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt), outputs.OutDir(folder, run=RUN) as out:
        out.progress(n_written=3)
        raise KeyboardInterrupt
    doc = json.loads((folder / outputs.MANIFEST).read_text())
    assert doc["status"] == "partial" and doc["error"].startswith("KeyboardInterrupt")
    err = capsys.readouterr().err
    assert "interrupted" in err and "n_written 3" in err and "same command resumes" in err
    assert not (folder / outputs.LOCK).exists()


def test_diff_fields_names_nested_and_missing_fields():
    saved = {"a": 1, "loss": {"force": 1.0, "motion": 2.0}, "gone": 3}
    now = {"a": 1, "loss": {"force": 2.0, "motion": 2.0}, "new": [1, 2]}
    assert outputs.diff_fields(saved, now) == [
        "loss.force: 1.0 (saved) vs 2.0 (now)",
        "gone: 3 (saved) vs absent (now)",
        "new: absent (saved) vs [1, 2] (now)",
    ]
    assert outputs.diff_fields(saved, saved) == []


def test_provenance_names_the_commit_of_this_checkout():
    p = outputs.provenance(["x"])
    assert p["command"] == ["x"] and p["machine"]["cores"] == os.cpu_count()
    if (pathlib.Path(__file__).resolve().parents[2] / ".git").exists():
        assert len(p["commit"]) == 40 and isinstance(p["dirty"], bool)
    assert time.strptime(p["date"], "%Y-%m-%d %H:%M UTC")


def test_force_removes_only_this_runs_files_and_a_killed_writers_leftovers(tmp_path):
    folder = tmp_path / "out"
    with outputs.OutDir(folder, run=RUN) as out:  # a run stopped before writing anything
        pass
    (folder / "notes.txt").write_text("mine")
    (tmp_path / "notes.txt").write_text("outside")
    (folder / ".dist_force_mae.tmp-4242.png").write_bytes(b"half")  # a SIGKILLed writer's
    manifest = json.loads((folder / outputs.MANIFEST).read_text())
    up = os.path.join(os.pardir, "notes.txt")  # the parent folder's notes.txt
    manifest["outputs"] = [up, "/etc", os.pardir]  # names outside the folder: ignored
    (folder / outputs.MANIFEST).write_text(json.dumps(manifest))
    with outputs.OutDir(folder, run={**RUN, "n": 48}, force=True) as out:
        assert out.state == "new"
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt", outputs.MANIFEST]
    assert (tmp_path / "notes.txt").read_text() == "outside"  # the parent's file untouched


def test_force_replaces_a_folder_whose_manifest_is_unreadable(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / outputs.MANIFEST).write_text('{"run": ')  # truncated
    (folder / "rows.csv").write_text("x")
    with pytest.raises(outputs.OutDirError, match=r"run manifest .* is unreadable"):
        with outputs.OutDir(folder, run=RUN):
            pass
    with outputs.OutDir(folder, run=RUN, force=True) as out:
        assert out.state == "new"
    assert not (folder / "rows.csv").exists()  # nothing said whose it was: cleared whole


def test_a_folder_that_cannot_be_made_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(outputs.OutDirError, match=r"cannot use .* as a result folder"):
        with outputs.OutDir(tmp_path / "file" / "sub", run=RUN):
            pass
