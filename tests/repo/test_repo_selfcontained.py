"""The repository stands alone: nothing in it cites a file outside it.

A user who clones the repository must be able to follow every citation. The readings of the
paper and the measured MJX/JAX facts live in docs/ (docs/README.md); code, tests and the
README cite them as `docs/<name>.md`. This test scans every tracked text file and fails, with
the file:line list, on
- references to notes outside the repository: a `shared/` or `notes/` directory, `../`
  paths to a sibling checkout, absolute paths of a developer's machine, and the bare note
  names that docs/ replaced (a paper-reading note without the docs/ path, a facts file not
  under docs/);
- a cited `docs/...md` that does not exist;
- in docs/, a cited `tests/...py::test_name` or backticked repository path that does not
  exist (so the documentation cannot go stale silently).
"""

import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
SELF = pathlib.Path(__file__).resolve().relative_to(ROOT).as_posix()

# Patterns are assembled from pieces so this file's own source does not match them.
_S, _N = "shared", "notes"
FORBIDDEN = {
    "a shared/ directory outside the repository": re.compile(rf"(?<![\w.-]){_S}/"),
    "a notes/ directory outside the repository": re.compile(rf"(?<![\w.-]){_N}/\w+\.md"),
    "a path into a sibling checkout": re.compile(r"\.\./(?:" + _S + r"|" + _N + r"|main|wt_)"),
    "an absolute path of a developer machine": re.compile(r"(?<![\w.])/(?:work|home)/\w"),
    "the paper-reading note (use docs/paper_readings.md)": re.compile(
        r"\bpaper" + r"_reading(?!s\.md)\b"
    ),
    "the facts note outside docs/ (use docs/mjx_facts.md)": re.compile(
        r"(?<!docs/)\bmjx" + r"_facts\.md"
    ),
}
DOCS_CITATION = re.compile(r"\bdocs/[\w./-]+\.md")
TEST_CITATION = re.compile(r"\b(tests/[\w/]+\.py)::(\w+)")
MD_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
BACKTICK_PATH = re.compile(r"`((?:vaufic_jax|scenes|tests|experiments|tuning|docs|\.ci)/[\w./-]+)`")


def _tracked_files() -> list[pathlib.Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        ).stdout.decode()
        names = [n for n in out.split("\0") if n]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (e.g. an sdist)
        skip = {".git", ".venv", ".jax_cache", "__pycache__", ".pytest_cache", "results"}
        names = [
            p.relative_to(ROOT).as_posix()
            for p in ROOT.rglob("*")
            if p.is_file() and not skip & set(p.relative_to(ROOT).parts)
        ]
    return [ROOT / n for n in names if n != SELF and (ROOT / n).is_file()]


def _text_lines() -> list[tuple[str, int, str]]:
    rows = []
    for path in _tracked_files():
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary (figures, video)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
        rel = path.relative_to(ROOT).as_posix()
        rows += [(rel, i, line) for i, line in enumerate(text.splitlines(), 1)]
    return rows


LINES = _text_lines()


def test_the_scan_sees_the_repository():
    files = {f for f, _, _ in LINES}
    assert {"README.md", "pyproject.toml", "vaufic_jax/__init__.py"} <= files, sorted(files)[:20]
    assert {"docs/paper_readings.md", "docs/mjx_facts.md"} <= files


# Inside docs/ a file cites its neighbours by relative links (`[x](mjx_facts.md)`), checked
# by test_docs_links_resolve instead.
IN_DOCS_ALLOWED = {"the facts note outside docs/ (use docs/mjx_facts.md)"}


@pytest.mark.parametrize("what", list(FORBIDDEN))
def test_no_reference_to_files_outside_the_repository(what):
    pattern = FORBIDDEN[what]
    hits = [
        f"{f}:{i}: {line.strip()}"
        for f, i, line in LINES
        if pattern.search(line) and not (f.startswith("docs/") and what in IN_DOCS_ALLOWED)
    ]
    assert not hits, f"{what}:\n" + "\n".join(hits)


def test_cited_docs_exist():
    missing = [
        f"{f}:{i}: {m}"
        for f, i, line in LINES
        for m in DOCS_CITATION.findall(line)
        if not (ROOT / m).is_file()
    ]
    assert not missing, "cited docs that do not exist:\n" + "\n".join(missing)


def test_docs_links_resolve():
    """Relative markdown links in docs/ and the README point at files that exist."""
    broken = []
    for f, i, line in LINES:
        if f.endswith(".md"):
            for target in MD_LINK.findall(line):
                if "://" not in target and not (ROOT / f).parent.joinpath(target).exists():
                    broken.append(f"{f}:{i}: {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_docs_cite_tests_and_paths_that_exist():
    stale = []
    for f, i, line in LINES:
        if not f.startswith("docs/"):
            continue
        for path, name in TEST_CITATION.findall(line):
            test_file = ROOT / path
            if not test_file.is_file() or not re.search(
                rf"^def {name}\(", test_file.read_text(), re.M
            ):
                stale.append(f"{f}:{i}: {path}::{name}")
        for path in BACKTICK_PATH.findall(line):
            path = path.split("::")[0]
            if not (ROOT / path).exists():
                stale.append(f"{f}:{i}: {path}")
    assert not stale, "docs cite tests or files that do not exist:\n" + "\n".join(stale)
