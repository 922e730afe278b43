"""Every committed result JSON says where it comes from: a `provenance` object with the
command, the commit, the dirty flag, the machine and the date (docs/outputs.md).

Files written before provenance was recorded carry a backfilled one: the commit that added
the file (or the one the file itself records), `commit_source` saying so, and command,
machine and date from the file's own fields, "not recorded" where it has none. The
results index (docs/results.md) shows them.
"""

import json
import pathlib
import re
import subprocess

import pytest

from vaufic_jax import claims

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIELDS = ("command", "commit", "dirty", "machine", "date")
TRACKED = claims.tracked_files(ROOT)
pytestmark = pytest.mark.skipif(TRACKED is None, reason="not a git checkout")


def _results() -> dict[str, dict]:
    return {
        f: json.loads((ROOT / f).read_text(encoding="utf-8"))
        for f in claims.result_files(ROOT, TRACKED or set())
    }


def test_the_result_files_are_found():
    files = claims.result_files(ROOT, TRACKED or set())
    assert len(files) > 50, files
    assert all(f.endswith(".json") and "/results/" in f for f in files)


def test_every_committed_result_json_carries_a_provenance_with_a_commit():
    bad = []
    for f, doc in _results().items():
        p = doc.get("provenance") if isinstance(doc, dict) else None
        if not isinstance(p, dict):
            bad.append(f"{f}: no provenance object")
        elif missing := [k for k in FIELDS if k not in p]:
            bad.append(f"{f}: provenance lacks {', '.join(missing)}")
        elif not (isinstance(p["commit"], str) and re.fullmatch(r"[0-9a-f]{7,40}", p["commit"])):
            bad.append(f"{f}: provenance commit {p['commit']!r}")
    assert not bad, f"{len(bad)} result files without a provenance commit:\n" + "\n".join(bad)


def test_the_commits_exist_and_backfilled_ones_say_so():
    docs = {
        f: d["provenance"] for f, d in _results().items() if isinstance(d.get("provenance"), dict)
    }
    commits = sorted({p["commit"] for p in docs.values() if isinstance(p.get("commit"), str)})
    out = subprocess.run(
        ["git", "-C", str(ROOT), "cat-file", "--batch-check"],
        input="".join(f"{c}^{{commit}}\n" for c in commits),
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.splitlines()
    unknown = [c for c, line in zip(commits, out, strict=True) if line.endswith("missing")]
    assert not unknown, f"commits not in this repository: {unknown}"
    for f, p in docs.items():
        if "commit_source" in p:  # a backfilled provenance: nothing invented
            assert p["commit_source"].startswith(("backfilled:", "recorded by the run")), f
            assert p["dirty"] in (True, False, "not recorded"), f


def test_a_tuning_checkpoint_records_its_provenance(tmp_path):
    import jax.numpy as jnp

    from vaufic_jax import controller, outputs, tuning
    from vaufic_jax.tuning import checkpoint

    cfg = tuning.TunerConfig(names=("C_m",)).validate()
    base = controller.make_params()
    theta = {"C_m": jnp.asarray(0.0)}
    checkpoint.save_checkpoint(tmp_path / "ckpt", cfg, 1, theta, {"m": jnp.zeros(1)}, [], base)
    doc = json.loads((tmp_path / "ckpt" / "params.json").read_text())
    assert set(FIELDS) <= set(doc["provenance"])
    assert doc["provenance"]["commit"] == outputs.commit()["commit"]
