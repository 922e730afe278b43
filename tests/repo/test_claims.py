"""Every number in README.md, docs/ and the studies' READMEs that cites a result file
agrees with that file, and docs/results.md is the index the generator writes now.

The syntax and the checker: `vaufic_jax/claims.py`. A failure lists `doc:line: text vs
value`; fix the number in the doc (or the citation), then regenerate the index with
`python -m vaufic_jax.claims --write docs/results.md`. Pure Python, no jax.
"""

import decimal
import json
import pathlib

import pytest

from vaufic_jax import claims

ROOT = pathlib.Path(__file__).resolve().parents[2]
# The docs folder's name apart from its files' names, so that test_repo_selfcontained does
# not read the temporary trees' pages below as citations of pages in this repository.
D = "docs"


def test_every_claim_matches_its_file():
    bad = [r.message() for r in claims.check_all(ROOT) if not r.ok]
    assert not bad, f"{len(bad)} claims disagree with their files:\n" + "\n".join(bad)


def test_the_results_index_is_current():
    path = ROOT / claims.INDEX
    assert path.exists(), f"{claims.INDEX} is missing: run {claims.GENERATOR}"
    assert path.read_text(encoding="utf-8") == claims.render_index(ROOT), (
        f"{claims.INDEX} is stale: run {claims.GENERATOR}"
    )


def test_the_index_lists_every_committed_result_json():
    text = (ROOT / claims.INDEX).read_text(encoding="utf-8")
    files = claims.result_files(ROOT, claims.tracked_files(ROOT))
    assert files, "no committed result JSON found"
    missing = [f for f in files if f"[{f}](../{f})" not in text]
    assert not missing, missing


# ---------------------------------------------------------------------------------------------
# The parser and the comparison, on small files


@pytest.fixture
def repo(tmp_path):
    """A tiny tree: results/r.json and a writer of Markdown files citing it."""
    (tmp_path / "results").mkdir()
    doc = {
        "a": {"b": 6.45, "c": [1.0, 2.0, 0.0016], "s": "fast", "t": True, "n": None},
        "big": 9998,
        "frac": 0.245,
        "x/y": 3.0,
        "m~n": 4.0,
    }
    (tmp_path / "results" / "r.json").write_text(json.dumps(doc))
    (tmp_path / "docs").mkdir()

    def check(md: str, where: str = "README.md"):
        path = tmp_path / where
        path.write_text(md)
        return [claims.check(c, tmp_path, tracked=None) for c in claims.find_claims(path, tmp_path)]

    return check


def _one(results):
    assert len(results) == 1, results
    return results[0]


@pytest.mark.parametrize(
    ("text", "ok"),
    [("6.5", True), ("6.4", True), ("6.45", True), ("6.450", True), ("6", True), ("6.46", False),
     ("6.3", False), ("7", False)],
)  # fmt: skip
def test_rounding_to_the_displayed_decimals(repo, text, ok):
    # 6.45 lies halfway between 6.4 and 6.5: either display matches; 6 is 6.45 to 0 decimals
    r = _one(repo(f"angle [{text}](results/r.json#/a/b) deg\n"))
    assert r.ok is ok, r.message()
    if not ok:
        assert r.message() == f"README.md:1: {text} vs 6.45 (results/r.json#/a/b)"


def test_a_mismatch_names_doc_line_text_and_value(repo):
    r = _one(repo("one\n\nthe force [2.5](results/r.json#/a/c/1) N\n"))
    assert not r.ok
    assert r.message() == "README.md:3: 2.5 vs 2 (results/r.json#/a/c/1)"


def test_thousands_comma(repo):
    assert _one(repo("[9,998](results/r.json#/big) steps/s")).ok
    assert _one(repo("[9998](results/r.json#/big) steps/s")).ok
    assert not _one(repo("[9,990](results/r.json#/big) steps/s")).ok
    assert not _one(repo("[99,98](results/r.json#/big)")).ok  # not a thousands grouping


def test_factor_is_exact_in_decimal(repo):
    # 0.245 * 100 is 24.499999999999996 in floats, 24.5 in decimal: both 24 and 25 match
    assert _one(repo("[24](results/r.json#/frac*100) %")).ok
    assert _one(repo("[25](results/r.json#/frac*100) %")).ok
    assert _one(repo("[24.5](results/r.json#/frac*100) %")).ok
    assert not _one(repo("[26](results/r.json#/frac*100) %")).ok
    assert _one(repo("[-24.5](results/r.json#/frac*-100) %")).ok
    assert _one(repo("[1.6](results/r.json#/a/c/2*1e3) ms")).ok


def test_exponent_notation_rounds_to_significant_digits(repo):
    assert _one(repo("[1.6e-3](results/r.json#/a/c/2)")).ok
    assert _one(repo("[2e-3](results/r.json#/a/c/2)")).ok
    assert _one(repo("[1.60E-3](results/r.json#/a/c/2)")).ok
    assert not _one(repo("[1.7e-3](results/r.json#/a/c/2)")).ok
    assert not _one(repo("[1.6e-2](results/r.json#/a/c/2)")).ok


def test_pointer_escapes_and_percent_encoding(repo):
    assert _one(repo("[3](results/r.json#/x~1y)")).ok
    assert _one(repo("[4](results/r.json#/m~0n)")).ok
    assert _one(repo("[4](results/r.json#/m%7En)")).ok  # ~ percent-encoded, then ~0


@pytest.mark.parametrize(
    ("md", "problem"),
    [
        ("[6.5](results/r.json#/a/missing)", "6.5 vs missing pointer /a/missing (no key 'missing')"),
        ("[6.5](results/r.json#/a/c/3)", "6.5 vs missing pointer /a/c/3 (no index '3' in a list of 3)"),
        ("[6.5](results/r.json#/a/b/c)", "6.5 vs missing pointer /a/b/c ('c' below a float)"),
        ("[6.5](results/r.json#a/b)", "6.5 vs missing pointer a/b ('a/b' is not a JSON pointer (it starts with '/'))"),
        ("[6.5](results/r.json#/a/s)", '6.5 vs "fast" (not a number)'),
        ("[1](results/r.json#/a/t)", "1 vs true (not a number)"),
        ("[0](results/r.json#/a/n)", "0 vs null (not a number)"),
        ("[6.5](results/r.json#/a)", "6.5 vs {"),
        ("[6.5](results/nope.json#/a/b)", "6.5 vs no file results/nope.json"),
        ("[6.5](../outside.json#/a/b)", "6.5 vs no committed file a path outside the repository"),
        ("[about 6](results/r.json#/a/b)", "about 6 vs (the link text is not one number)"),
        ("[6.5 deg](results/r.json#/a/b)", "6.5 deg vs (the link text is not one number)"),
    ],
)  # fmt: skip
def test_failures_say_what_is_wrong(repo, md, problem):
    r = _one(repo(f"x {md} y\n"))
    assert not r.ok
    assert r.message().startswith(f"README.md:1: {problem}"), r.message()


def test_a_file_git_does_not_track_fails(repo, tmp_path):
    path = tmp_path / "README.md"
    path.write_text("[6.5](results/r.json#/a/b)")
    c = _one(claims.find_claims(path, tmp_path))
    assert claims.check(c, tmp_path, tracked={"results/r.json"}).ok
    r = claims.check(c, tmp_path, tracked=set())
    assert (
        r.message() == "README.md:1: 6.5 vs no committed file results/r.json (results/r.json#/a/b)"
    )


def test_paths_are_relative_to_the_markdown_file(repo):
    assert _one(repo("[6.5](../results/r.json#/a/b)", where=f"{D}/x.md")).ok
    r = _one(repo("[6.5](results/r.json#/a/b)", where=f"{D}/x.md"))
    assert r.message().startswith(f"{D}/x.md:1: 6.5 vs no file {D}/results/r.json")


def test_what_is_not_a_claim(repo):
    md = "\n".join(
        [
            "[the file](results/r.json) without a fragment",
            "[a page](guide.md#section) not JSON",
            "![a figure](results/fig.png)",
            "`[6.9](results/r.json#/a/b)` in a code span",
            "```",
            "[6.9](results/r.json#/a/b) in a fenced block",
            "```",
            "[6.5](results/r.json#/a/b) after the block",
        ]
    )
    results = repo(md)
    assert [(r.claim.line, r.claim.text, r.ok) for r in results] == [(8, "6.5", True)]


def test_several_claims_on_a_line_and_a_unicode_minus(repo):
    results = repo("[6.5](results/r.json#/a/b) and [\u22122](results/r.json#/a/c/1*-1)\n")
    assert [r.ok for r in results] == [True, True]


def test_matches_is_half_a_unit_of_the_last_digit():
    D = decimal.Decimal
    assert claims.matches(D("12.5"), D("12.45"))
    assert claims.matches(D("12.5"), D("12.549"))
    assert not claims.matches(D("12.5"), D("12.551"))
    assert claims.matches(D("1.2E+3"), D("1249"))
    assert not claims.matches(D("1.2E+3"), D("1251"))


def test_the_scanned_docs(tmp_path):
    for name in ["README.md", "CHANGELOG.md", f"{D}/a.md", f"{D}/sub/b.md", f"{D}/results.md",
                 "experiments/studies/s/README.md", "experiments/studies/s/notes.md"]:  # fmt: skip
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    got = [p.relative_to(tmp_path).as_posix() for p in claims.claim_docs(tmp_path)]
    assert got == ["README.md", f"{D}/a.md", f"{D}/sub/b.md", "experiments/studies/s/README.md"]


def test_provenance_of_reads_the_object_or_the_files_own_fields():
    p = claims.provenance_of({"provenance": {"command": "c", "commit": "abc", "dirty": False,
                                             "machine": {"date": "d1", "cpu": "X", "cores": 2,
                                                         "devices": ["cpu:0"]}}})  # fmt: skip
    assert (p["command"], p["commit"], p["dirty"], p["date"]) == ("c", "abc", False, "d1")
    assert claims.machine_text(p["machine"]) == "X, 2 cores, cpu:0"
    q = claims.provenance_of({"command": "old", "machine": {"cpu": "Y"}})
    assert (q["command"], q["commit"], q["date"]) == ("old", None, None)
    assert claims.provenance_of([1, 2])["commit"] is None
