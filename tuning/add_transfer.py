"""Evaluate finished tuning runs under more contact models, without retraining them.

    python tuning/add_transfer.py --contact mujoco_analytic --reference mujoco_analytic \
        tuning/results/table1_paper_law tuning/results/optimize_gains

For each DIR (an `optimize_gains.py` output folder), Table I and the run's tuned gains are
evaluated on its held-out curvatures with the exact law, as `optimize_gains.py
--transfer-contact C --transfer-reference C` would have done at the end of the run
(`tuning.transfers`), and the entries are added to DIR/summary.json's "transfer" (an entry
of the same name is replaced; the training record and the other entries are kept). Each
added entry records the machine and the date it was measured on ("machine") and its
provenance (command, commit, dirty tree, machine, date: "provenance"). `tuning/front.py` then
compares them with the rest.
"""

import argparse
import json
import pathlib

import vaufic_jax  # noqa: F401  (sets the XLA CPU flag before jax loads)

# isort: split
from vaufic_jax import cli, controller, outputs, report, tuning
from vaufic_jax.contact import CONTACT_MODELS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+", type=pathlib.Path, help="optimize_gains.py output folders")
    ap.add_argument(
        "--contact",
        default="",
        help="comma list: the MJX loop under these models, the run's held-out vision",
    )
    ap.add_argument(
        "--reference",
        default="",
        help="comma list: the MJX loop and the C reference loop, oracle vision",
    )
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")
    cli.one_line_errors(ap)
    a = ap.parse_args()
    contacts, reference = ([c for c in x.split(",") if c] for x in (a.contact, a.reference))
    bad = sorted(set(contacts + reference) - set(CONTACT_MODELS))
    if bad or not (contacts or reference):
        ap.error(f"give --contact and/or --reference from {sorted(CONTACT_MODELS)} (got {bad})")
    runs = {}
    for run in a.runs:  # every run is read and checked before any is evaluated
        path = run / "summary.json"
        try:
            s = json.loads(path.read_text())
            cfg = tuning.TunerConfig.from_json(s["config"])
            runs[run] = s, cfg, tuning.load_params(path)
        except (OSError, KeyError, TypeError, ValueError, tuning.TuningError) as e:
            ap.error(f"{path}: {e}")
        if not cfg.n_heldout:
            ap.error(f"{path}: the run has no held-out evaluation (n_heldout = 0)")
    # where, when and from which code; the provenance (command, commit, dirty, machine, date)
    stamp = {**report.machine(), **outputs.commit()}, outputs.provenance()
    for run, (s, cfg, tuned) in runs.items():
        lock = outputs.FolderLock(run)  # no other writer of the run while it is updated
        lock.acquire()
        try:
            _add(run, s, cfg, tuned, contacts, reference, stamp)
        finally:
            lock.release()


def _add(run, s, cfg, tuned, contacts, reference, stamp) -> None:
    """Add the transfers of one run to its summary.json (read again under the lock, so no
    other writer's update is lost; written atomically)."""
    s = json.loads((run / "summary.json").read_text())
    added = tuning.transfers(cfg, controller.make_params(), tuned, contacts, reference)
    for name, entry in added.items():
        s.setdefault("transfer", {})[name] = {**entry, "machine": stamp[0], "provenance": stamp[1]}
        for k, g in entry["goals"].items():
            if isinstance(g, dict) and g["met"] is not None:
                print(f"{run.name} {name} {k:26s} table1 {g['table1']:8.4g}  "
                      f"tuned {g['tuned']:8.4g}")  # fmt: skip
    outputs.write_atomic(run / "summary.json", json.dumps(s, indent=1, default=float))
    print(f"wrote {run}/summary.json: {', '.join(added)}", flush=True)


if __name__ == "__main__":
    cli.run(main)
