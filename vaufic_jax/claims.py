"""Numbers in the docs that cite a result file, checked against it; docs/results.md made.

A claim is a Markdown link whose target is a committed `.json` with a JSON Pointer
(RFC 6901) as its fragment, optionally followed by `*FACTOR`; its text is the number as
displayed (units and `%` stay outside the link):

    motion MAE x [12.5](experiments/results/paper/metrics.json#/motion/mae_mm/0) mm
    force [-24](../tuning/results/x/summary.json#/relative/force*100) %

- the path is relative to the Markdown file (as GitHub resolves it);
- the text is one number: `12.5`, `-24`, `0.29`, `1.6e-3`, `9,998` (thousands commas);
- the value at the pointer, times FACTOR, rounded to the text's decimals (for exponent
  notation: to its significant digits), must equal the text. A value exactly halfway
  between two displayed numbers matches either. The product is computed in decimal, so
  `0.245*100` is 24.5, not 24.499999999999996.

Scanned: README.md, docs/**/*.md (docs/results.md, which this module generates, excepted)
and experiments/studies/*/README.md. Links inside fenced code blocks and `code spans` are
examples, not claims.

    python -m vaufic_jax.claims                          # check: failures, exit 1 if any
    python -m vaufic_jax.claims --write docs/results.md  # write the index (claims, files)

The index lists every claim (where, the number, the file, the pointer, the value) and every
committed result JSON (a `.json` under a folder named `results`) with its provenance:
command, commit, dirty tree, machine, date (the file's `provenance` object, as
`vaufic_jax.outputs` writes it; a file without one: its own top-level fields). Pure Python
(no jax): `tests/repo/test_claims.py` runs it in well under a second.
"""

from __future__ import annotations

import argparse
import dataclasses
import decimal
import json
import pathlib
import re
import subprocess
import sys
import urllib.parse
from collections.abc import Iterable, Sequence
from typing import Any

from vaufic_jax.errors import Error

ROOT = pathlib.Path(__file__).resolve().parents[1]
INDEX = "docs/results.md"
GENERATOR = f"python -m vaufic_jax.claims --write {INDEX}"
NOT_RECORDED = "not recorded"

# [text](target): the target has no spaces (a title is not supported) and no ")".
LINK = re.compile(r"(?<!!)\[([^\]\n]*)\]\(([^()\s]+)\)")
FENCE = re.compile(r"^\s{0,3}(`{3,}|~{3,})")
CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")
# One displayed number: optional sign, digits with optional thousands commas, optional
# decimals, optional exponent. A Unicode minus is read as "-".
NUMBER = re.compile(r"[-+]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:[eE][-+]?\d+)?")
FACTOR = re.compile(r"^(.*)\*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)$")


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim link: where it is (doc, line), its text, and what it cites."""

    doc: str  # the Markdown file, relative to the repository root (POSIX)
    line: int
    text: str  # the link text: the number as displayed
    target: str  # the link target as written
    file: str  # the cited file, relative to the root ("" when it resolves outside it)
    pointer: str  # the JSON Pointer (percent-decoded)
    factor: str | None  # the FACTOR as written, or None


@dataclasses.dataclass(frozen=True)
class Result:
    """A claim checked: the value found (None when there is none) and the verdict."""

    claim: Claim
    value: Any
    ok: bool
    problem: str  # "" when ok; else what the text is compared with ("6.45", "missing ...")

    def message(self) -> str:
        """`doc:line: text vs value` (with the file and pointer)."""
        c = self.claim
        return f"{c.doc}:{c.line}: {c.text} vs {self.problem} ({c.target})"


# ---------------------------------------------------------------------------------------------
# Finding claims


def claim_docs(root: pathlib.Path = ROOT) -> list[pathlib.Path]:
    """The Markdown files whose claims are checked (sorted, those that exist; in a checkout
    only those git tracks, so the index is the same in a fresh clone)."""
    docs = [root / "README.md"]
    docs += sorted((root / "docs").rglob("*.md"))
    docs += sorted((root / "experiments" / "studies").glob("*/README.md"))
    tracked = tracked_files(root)
    return [
        p
        for p in docs
        if p.is_file()
        and p.resolve() != (root / INDEX).resolve()
        and (tracked is None or p.resolve().relative_to(root.resolve()).as_posix() in tracked)
    ]


def _prose(lines: Iterable[str]) -> Iterable[tuple[int, str]]:
    """(line number, text) outside fenced code blocks, with code spans blanked."""
    fence = None
    for i, line in enumerate(lines, 1):
        m = FENCE.match(line)
        if fence is None and m:
            fence = m.group(1)[0] * len(m.group(1))
            continue
        if fence is not None:
            if m and m.group(1).startswith(fence):
                fence = None
            continue
        yield i, CODE_SPAN.sub(lambda s: " " * len(s.group(0)), line)


def parse_target(target: str) -> tuple[str, str, str | None] | None:
    """(path, pointer, factor) of a link target `PATH.json#POINTER[*FACTOR]`, or None when
    the link is not a claim (not a `.json`, or no fragment)."""
    path, sep, fragment = target.partition("#")
    if not sep or not urllib.parse.unquote(path).endswith(".json"):
        return None
    m = FACTOR.match(fragment)
    pointer, factor = (m.group(1), m.group(2)) if m else (fragment, None)
    return urllib.parse.unquote(path), urllib.parse.unquote(pointer), factor


def find_claims(doc: pathlib.Path, root: pathlib.Path = ROOT) -> list[Claim]:
    """Every claim link in one Markdown file."""
    rel = doc.resolve().relative_to(root.resolve()).as_posix()
    claims = []
    for i, line in _prose(doc.read_text(encoding="utf-8").splitlines()):
        for m in LINK.finditer(line):
            parsed = parse_target(m.group(2))
            if parsed is None:
                continue
            path, pointer, factor = parsed
            file = (doc.parent / path).resolve()
            try:
                file_rel = file.relative_to(root.resolve()).as_posix()
            except ValueError:
                file_rel = ""
            claims.append(Claim(rel, i, m.group(1), m.group(2), file_rel, pointer, factor))
    return claims


def all_claims(root: pathlib.Path = ROOT) -> list[Claim]:
    return [c for doc in claim_docs(root) for c in find_claims(doc, root)]


# ---------------------------------------------------------------------------------------------
# Checking them


class PointerError(Error, ValueError):
    """A JSON Pointer that names no value of its document."""


def resolve_pointer(doc: Any, pointer: str) -> Any:
    """The value at an RFC 6901 JSON Pointer ("" is the whole document)."""
    if pointer == "":
        return doc
    if not pointer.startswith("/"):
        raise PointerError(f"{pointer!r} is not a JSON pointer (it starts with '/')")
    value = doc
    for raw in pointer[1:].split("/"):
        token = raw.replace("~1", "/").replace("~0", "~")
        if isinstance(value, dict):
            if token not in value:
                raise PointerError(f"no key {token!r}")
            value = value[token]
        elif isinstance(value, list):
            if not re.fullmatch(r"0|[1-9]\d*", token) or int(token) >= len(value):
                raise PointerError(f"no index {token!r} in a list of {len(value)}")
            value = value[int(token)]
        else:
            raise PointerError(f"{token!r} below a {type(value).__name__}")
    return value


def parse_number(text: str) -> decimal.Decimal | None:
    """The displayed number as a Decimal (its exponent is the displayed precision), or
    None when the text is not one number."""
    s = text.strip().replace("\u2212", "-")
    if not NUMBER.fullmatch(s):
        return None
    return decimal.Decimal(s.replace(",", ""))


def matches(shown: decimal.Decimal, value: decimal.Decimal) -> bool:
    """Whether `value` rounds to `shown` at `shown`'s precision (a tie matches either
    neighbour): |value - shown| <= half a unit of the last displayed digit."""
    half = decimal.Decimal(5).scaleb(shown.as_tuple().exponent - 1)
    return abs(value - shown) <= half


def _is_number(v: Any) -> bool:
    return (
        isinstance(v, int | float) and not isinstance(v, bool) and v == v and abs(v) != float("inf")
    )


def check(claim: Claim, root: pathlib.Path = ROOT, tracked: set[str] | None = None) -> Result:
    """Resolve a claim's file and pointer and compare the value with its text.
    `tracked`: the committed files (None: any existing file counts)."""
    shown = parse_number(claim.text)
    if shown is None:
        return Result(claim, None, False, "(the link text is not one number)")
    if not claim.file or (tracked is not None and claim.file not in tracked):
        where = claim.file or "a path outside the repository"
        return Result(claim, None, False, f"no committed file {where}")
    path = root / claim.file
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return Result(claim, None, False, f"no file {claim.file}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        return Result(claim, None, False, f"unreadable {claim.file} ({type(e).__name__})")
    try:
        value = resolve_pointer(doc, claim.pointer)
    except PointerError as e:
        return Result(claim, None, False, f"missing pointer {claim.pointer} ({e})")
    if not _is_number(value):
        return Result(claim, value, False, f"{json.dumps(value)[:60]} (not a number)")
    scaled = decimal.Decimal(repr(value))
    if claim.factor is not None:
        scaled *= decimal.Decimal(claim.factor)
    if matches(shown, scaled):
        return Result(claim, value, True, "")
    return Result(claim, value, False, _plain(scaled))


def _plain(d: decimal.Decimal) -> str:
    s = f"{d.normalize():f}" if abs(d.adjusted()) < 12 else str(d.normalize())
    return s


def tracked_files(root: pathlib.Path = ROOT) -> set[str] | None:
    """The files git tracks under `root` (None outside a checkout)."""
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "ls-files", "-z"],
            capture_output=True,
            check=True,
            timeout=60,
        ).stdout.decode()
    except (OSError, subprocess.SubprocessError):
        return None
    return {n for n in out.split("\0") if n}


def check_all(root: pathlib.Path = ROOT) -> list[Result]:
    tracked = tracked_files(root)
    return [check(c, root, tracked) for c in all_claims(root)]


# ---------------------------------------------------------------------------------------------
# The index


def result_files(root: pathlib.Path = ROOT, tracked: set[str] | None = None) -> list[str]:
    """The committed result JSONs: `.json` files below a folder named `results`."""
    names = tracked if tracked is not None else _walk(root)
    return sorted(
        n for n in names if n.endswith(".json") and "results" in pathlib.PurePosixPath(n).parts[:-1]
    )


def _walk(root: pathlib.Path) -> set[str]:
    skip = {".git", ".venv", ".jax_cache", "__pycache__", ".pytest_cache"}
    return {
        p.relative_to(root).as_posix()
        for p in root.rglob("*.json")
        if p.is_file() and not skip & set(p.relative_to(root).parts)
    }


def provenance_of(doc: Any) -> dict[str, Any]:
    """command, commit, dirty, machine, date, commit_source of a result document: its
    `provenance` object, else its own top-level fields (None where absent)."""
    if not isinstance(doc, dict):
        return dict.fromkeys(("command", "commit", "dirty", "machine", "date", "commit_source"))
    p = doc.get("provenance")
    src = p if isinstance(p, dict) else doc
    machine = src.get("machine")
    date = src.get("date")
    if date is None and isinstance(machine, dict):
        date = machine.get("date")
    return {
        "command": src.get("command"),
        "commit": src.get("commit"),
        "dirty": src.get("dirty"),
        "machine": machine,
        "date": date,
        "commit_source": src.get("commit_source"),
    }


def machine_text(machine: Any) -> str:
    """A machine record (`report.machine`) in a few words: cpu, cores, devices."""
    if machine is None:
        return NOT_RECORDED
    if not isinstance(machine, dict):
        return str(machine)
    parts = [str(machine["cpu"])] if machine.get("cpu") else []
    if machine.get("cores"):
        parts.append(f"{machine['cores']} cores")
    devices = machine.get("devices")
    if isinstance(devices, list) and devices:
        parts.append(
            ", ".join(map(str, devices)) if len(devices) <= 2 else f"{len(devices)} x {devices[0]}"
        )
    return ", ".join(parts) or NOT_RECORDED


def _cell(text: Any, code: bool = False) -> str:
    if text is None or text == "":
        return NOT_RECORDED
    s = " ".join(str(text).split()).replace("|", "\\|")
    return f"`{s}`" if code and "`" not in s and s != NOT_RECORDED else s


def _link(from_doc: str, to: str, text: str | None = None) -> str:
    rel = pathlib.PurePosixPath(*[".."] * (len(pathlib.PurePosixPath(from_doc).parts) - 1), to)
    return f"[{text or to}]({rel.as_posix()})"


def _value_text(v: Any) -> str:
    if v is None:
        return "-"
    return f"{v:.6g}" if _is_number(v) else _cell(json.dumps(v)[:40])


def _commit_text(p: dict[str, Any]) -> str:
    if not p["commit"]:
        return NOT_RECORDED
    c = str(p["commit"])[:10]
    src = p.get("commit_source")
    return f"{c} (backfilled)" if isinstance(src, str) and src.startswith("backfilled") else c


def _dirty_text(p: dict[str, Any]) -> str:
    return {True: "yes", False: "no"}.get(p["dirty"], NOT_RECORDED)


def render_index(root: pathlib.Path = ROOT, index: str = INDEX) -> str:
    """docs/results.md: every claim and every committed result JSON with its provenance."""
    tracked = tracked_files(root)
    results = [check(c, root, tracked) for c in all_claims(root)]
    files = result_files(root, tracked)
    n_bad = sum(not r.ok for r in results)
    out = [
        "# Results index",
        "",
        f"Generated by `{GENERATOR}` from the claim links in README.md, docs/ and",
        "experiments/studies/*/README.md, and from the committed result files: do not edit it",
        "by hand (`tests/repo/test_claims.py` checks that it is current and that every claim",
        "matches its file). A claim is a number written as a link to a result file with a",
        "JSON Pointer to its value (`vaufic_jax/claims.py` says the syntax).",
        "",
        f"## Claims ({len(results)}, {n_bad} not matching their file)",
        "",
    ]
    if results:
        out += [
            "| where | number | file | pointer | value | matches |",
            "|---|---|---|---|---|---|",
        ]
        for r in results:
            c = r.claim
            pointer = c.pointer + (f" *{c.factor}" if c.factor else "")
            value = _value_text(r.value)
            file = _link(index, c.file) if c.file else _cell(c.target)
            out.append(
                f"| {_link(index, c.doc, f'{c.doc}:{c.line}')} | {_cell(c.text)} | {file} | "
                f"`{_cell(pointer)}` | {value} | {'yes' if r.ok else 'NO: ' + _cell(r.problem)} |"
            )
    else:
        out.append("No claim links yet.")
    n_commit = 0
    rows = []
    for name in files:
        try:
            doc = json.loads((root / name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            doc = None
        p = provenance_of(doc)
        n_commit += bool(p["commit"])
        rows.append(
            f"| {_link(index, name, name)} | {_cell(p['command'], code=True)} | "
            f"{_commit_text(p)} | {_dirty_text(p)} | {_cell(machine_text(p['machine']))} | "
            f"{_cell(p['date'])} |"
        )
    out += [
        "",
        f"## Result files ({len(files)}, {n_commit} with a commit)",
        "",
        'Each committed result JSON with its provenance. "backfilled": the run predates',
        "recorded provenance, and the commit is the one that added the file (the file's",
        '`provenance.commit_source` says so); "not recorded": the file does not say.',
        "",
        "| file | command | commit | dirty | machine | date |",
        "|---|---|---|---|---|---|",
        *rows,
    ]
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m vaufic_jax.claims",
        description="Check every number in README.md, docs/ and the studies' READMEs that "
        "cites a result file against that file; --write the index (docs/results.md).",
    )
    ap.add_argument("--write", metavar="PATH", help=f"write the index there (e.g. {INDEX})")
    args = ap.parse_args(argv)
    results = check_all()
    bad = [r for r in results if not r.ok]
    for r in bad:
        print(r.message(), file=sys.stderr)
    if args.write:
        path = pathlib.Path(args.write).resolve()
        # links are relative to the index's place in the tree (outside it: as docs/results.md)
        index = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else INDEX
        path.write_text(render_index(ROOT, index), encoding="utf-8")
        print(f"wrote {path}: {len(results)} claims, {len(bad)} not matching")
        return 0
    print(f"{len(results)} claims, {len(bad)} not matching their file")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
