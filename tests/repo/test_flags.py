"""Command-line flags from config dataclasses (vaufic_jax.flags) and the commands built on
them: every config field is a flag, defaults round-trip to the dataclass's defaults, older
spellings still parse, and the installed commands' parsers take what the scripts took."""

import argparse
import dataclasses

import pytest

from vaufic_jax import batch, flags, tuning
from vaufic_jax.commands import batch as batch_command
from vaufic_jax.commands import tune as tune_command


@dataclasses.dataclass(frozen=True)
class Inner:
    """An inner config.

    width_m: a width, m.
    """

    width_m: float = 0.5
    on: bool = True


@dataclasses.dataclass(frozen=True)
class Outer:
    """A config.

    steps: how many steps; a help
      that continues on the next line.
    window_s: an optional window, s.
    """

    steps: int = 3
    window_s: float | None = None
    names: tuple[str, ...] = ("a", "b")
    contact: str | tuple[str, ...] = "smooth"
    inner: Inner = Inner()


def _parse(argv, **kw):
    ap = argparse.ArgumentParser()
    flags.add(ap, Outer, **kw)
    return ap, ap.parse_args(argv)


def test_defaults_round_trip():
    _, a = _parse([])
    assert Outer(**flags.values(a, Outer)) == Outer()


def test_each_kind_of_field_parses():
    _, a = _parse(
        ["--steps", "7", "--window-s", "0.25", "--names", "x,y", "z", "--contact", "p", "q",
         "--inner-width-m", "2", "--no-inner-on"]
    )  # fmt: skip
    assert Outer(**flags.values(a, Outer)) == Outer(
        steps=7, window_s=0.25, names=("x", "y", "z"), contact=("p", "q"),
        inner=Inner(width_m=2.0, on=False),
    )  # fmt: skip
    _, a = _parse(["--window-s", "none", "--contact", "mujoco"])
    cfg = Outer(**flags.values(a, Outer))
    assert cfg.window_s is None and cfg.contact == "mujoco"  # one value stays a str


def test_aliases_choices_none_values_and_help():
    ap, a = _parse(
        ["--window", "0", "--steps", "2"],
        aliases={"window_s": "--window"},
        none_values={"window_s": (0.0,)},
        choices={"names": ("a", "b", "x")},
    )
    assert flags.values(a, Outer)["window_s"] is None
    with pytest.raises(SystemExit):
        ap.parse_args(["--names", "nope"])
    text = " ".join(ap.format_help().split())
    assert "that continues on the next line" in text and "a width, m" in text


def test_skip_and_unsupported_fields():
    @dataclasses.dataclass(frozen=True)
    class WithDict:
        table: dict | None = None
        n: int = 1

    with pytest.raises(TypeError, match="table"):
        flags.add(argparse.ArgumentParser(), WithDict)
    ap = argparse.ArgumentParser()
    flags.add(ap, WithDict, skip=("table",))
    assert flags.values(ap.parse_args([]), WithDict) == {"n": 1}


def test_every_tuner_and_batch_field_is_a_flag():
    """A new config field is a new flag: the commands' parsers cover every field but those
    they build from flags of their own."""
    for parser, cls, own in (
        (tune_command.parser(), tuning.TunerConfig, {"names", "loss", "start"}),
        (batch_command.parser(), batch.BatchConfig, {"params", "devices"}),
    ):
        dests = {a.dest for a in parser._actions}
        for f in dataclasses.fields(cls):
            if f.name in own:
                continue
            if dataclasses.is_dataclass(f.type if not isinstance(f.type, str) else None):
                continue
            assert any(d.startswith(f"{cls.__name__}:{f.name}") for d in dests), f.name


def test_tune_command_keeps_the_old_spellings():
    old, _ = tune_command.parse_config(
        ["--out", "/tmp/x", "--duration", "4", "--lr", "0.2", "--estimator", "alpha_order",
         "--samples", "8", "--backtrack", "-1", "--clip-factor", "0", "--no-stratify",
         "--no-checkpoint", "--truncate", "0"]
    )  # fmt: skip
    new, _ = tune_command.parse_config(
        ["--out", "/tmp/x", "--duration-s", "4", "--learning-rate", "0.2",
         "--estimator-name", "alpha_order", "--estimator-samples", "8", "--backtrack", "none",
         "--clip-factor", "none", "--no-stratify", "--no-checkpoint"]
    )  # fmt: skip
    assert old == new == tuning.TunerConfig(
        duration_s=4.0, learning_rate=0.2,
        estimator=tuning.EstimatorConfig(name="alpha_order", samples=8), backtrack=None,
        clip_factor=None, stratify=False, checkpoint=False,
    )  # fmt: skip


def test_batch_command_builds_the_config():
    ap = batch_command.parser()
    a = ap.parse_args(
        ["--out", "/tmp/x", "--n", "5", "--duration", "2", "--kinds", "flat,step", "--chunk",
         "4", "--no-options-use-tanks", "--criteria-max-first-contact-s", "3"]
    )  # fmt: skip
    cfg = batch.BatchConfig(**flags.values(a, batch.BatchConfig))
    assert (cfg.n, cfg.duration_s, cfg.kinds, cfg.chunk_size) == (5, 2.0, ("flat", "step"), 4)
    assert cfg.options.use_tanks is False and cfg.criteria.max_first_contact_s == 3.0
    assert batch.BatchConfig(**flags.values(ap.parse_args(["--out", "x"]), batch.BatchConfig)) == (
        batch.BatchConfig()
    )
