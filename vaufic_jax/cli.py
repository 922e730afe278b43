"""What every script of the project shares: --force and --debug, and errors as one line.

    def main():
        ap = argparse.ArgumentParser(...)
        cli.add_output_flags(ap)
        args = ap.parse_args()
        cli.write_results(args, __file__, lambda out: out.write_json("result.json", ...))
        # (atomic, with provenance; a folder that holds this run, finished, is left as it is)

    if __name__ == "__main__":
        cli.run(main)

A user's mistake (a domain error, `vaufic_jax.Error`: bad settings, a folder that holds
another run, a gains file that misses a value, a checkpoint that does not match) ends the
script with one line on stderr, "error: ...", and exit code 2; `--debug` shows the
traceback instead. Ctrl-C ends it with exit code 130 after the result folder has said what
it kept (`outputs.OutDir`). Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import warnings
from collections.abc import Callable
from typing import Any

from vaufic_jax.errors import Error

# Flags that change how a run is shown or where it goes, not its results.
NOT_RESULTS = ("out", "force", "debug", "no_progress", "jax_cache", "resume", "max_hours")


def one_line_errors(ap: argparse.ArgumentParser) -> None:
    """The parser's own errors as one line (no usage block: --help has it)."""

    def error(message: str) -> None:
        ap.exit(2, f"{ap.prog}: error: {one_line(message)} (--help lists the flags)\n")

    ap.error = error


def add_output_flags(ap: argparse.ArgumentParser) -> None:
    """--force (replace what --out holds) and --debug (tracebacks for errors); the parser's
    own errors become one line too (`one_line_errors`)."""
    one_line_errors(ap)
    ap.add_argument(
        "--force",
        action="store_true",
        help="replace what --out holds (another run, or this run's finished or partial "
        "results) instead of refusing or resuming",
    )
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")


def add_table1_for(ap: argparse.ArgumentParser) -> None:
    """--table1-for NAME,...: the gains a --params file may omit, taken at Table I's value
    (`tuning.load_params(fill=...)`); without it a missing gain is an error."""
    ap.add_argument(
        "--table1-for",
        default="",
        type=lambda spec: tuple(n.strip() for n in spec.split(",") if n.strip()),
        help="gains that --params does not give, to take at Table I's value: K_p,K_i (or 'all')",
    )


def run_identity(script: str, args: argparse.Namespace) -> dict[str, Any]:
    """What a script's results depend on (`outputs.OutDir`'s run): the script, its flags
    less `NOT_RESULTS` (a path flag by the content it names, `outputs.file_identity`), and
    the code (`outputs.code_version`: the commit and any uncommitted diff)."""
    from vaufic_jax import outputs

    def value(v: Any) -> Any:
        if isinstance(v, pathlib.Path):
            return outputs.file_identity(v)
        if isinstance(v, list | tuple):
            return [value(x) for x in v]
        return v

    flags = {k: value(v) for k, v in sorted(vars(args).items()) if k not in NOT_RESULTS}
    return {"kind": pathlib.Path(script).stem, "args": flags, "code": outputs.code_version()}


def output_folder(args: argparse.Namespace, script: str, out: str = "out"):
    """The `outputs.OutDir` of a script's results: args.<out>, its run `run_identity`,
    --force from args. Use as `with cli.output_folder(args, __file__) as out:`; when
    `out.state == "done"` the folder already holds this run, finished (say so, return)."""
    from vaufic_jax import outputs

    return outputs.OutDir(
        getattr(args, out), run=run_identity(script, args), force=getattr(args, "force", False)
    )


def write_results(
    args: argparse.Namespace, script: str, work: Callable[[Any], None], out: str = "out"
) -> bool:
    """work(folder) inside `output_folder`, then mark the run complete; when the folder
    already holds this run, finished, say so and skip it. Returns whether work ran."""
    with output_folder(args, script, out) as folder:
        if folder.state == "done":
            print(done_message(folder))
            return False
        work(folder)
        folder.complete()
    return True


def done_message(out) -> str:
    """What a script says when its folder already holds this run, finished."""
    when = (out.prior or {}).get("finished")
    return f"{out.path} already holds this run, finished ({when}); nothing to do (--force runs it again)"


def run(main: Callable[[], None], argv: list[str] | None = None) -> None:
    """Call main(); turn domain errors into one line and exit code 2, Ctrl-C into 130."""
    from vaufic_jax.outputs import StaleLockWarning

    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    default_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, StaleLockWarning) and not debug:  # a report, not a bug
            print(f"warning: {one_line(message)}", file=sys.stderr)
        else:
            default_show(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        main()
    except KeyboardInterrupt:
        if debug:
            raise
        sys.exit(130)
    except Error as e:
        if debug:
            raise
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(2)


def one_line(e: BaseException | str) -> str:
    """The message of `e` on one line."""
    return " ".join(str(e).split()) or type(e).__name__
