"""The ablation study: VA-UFIC against each ablation on the same environments, paired.

    results = run_variants(ablation_configs(config))   {variant: rows}, sampled curvatures
    table = compare(results, base="va_ufic")            paired differences with bootstrap CIs
    compare_params(params_a, params_b, config)          two gain sets, the same statistics

Every variant runs the same environments (environment i depends on (seed, i) alone, so the
ablations differ from VA-UFIC only by the switch they turn off), and each metric is compared
environment by environment: d_i = metric_i(ablation) - metric_i(VA-UFIC), over the
environments where both ran without a loop failure and the metric is finite in both. The
mean of d with its percentile-bootstrap confidence interval (resampling environments,
`n_boot` resamples, seeded) says whether removing the mechanism changes the metric beyond
what the spread over curvatures allows (and beyond the metric's resolution, STUDY_METRICS); the median and the counts of environments made
worse / better say how the change is distributed.

The metrics (`STUDY_METRICS`, lower is better for each): the true normal-force error once
settled, the motion error after alignment (x and y), the alignment error in contact, the
fraction of time out of contact, the first-contact impact peak, the passivity excess (the
energy injected beyond what the tanks allow, `passivity`), and failure (1 - success).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from vaufic_jax import passivity
from vaufic_jax.controller import ControllerOptions
from vaufic_jax.errors import Error
from vaufic_jax.experiment import ABLATIONS

BASE = "va_ufic"


class AblationError(Error, ValueError):
    """An unknown ablation or a study without its base variant."""


# column -> (label, unit, resolution); every one is "lower is better". A mean difference
# within the resolution is called "no change" even when its CI excludes 0: below it lie the
# float32 rounding of different programs (~1e-4 N, ~1e-5 deg measured between variants that
# share a path) and differences no user would act on (ours: 0.05 N, 0.1 mm, 0.1 deg, 0.1 %
# of the time, 1 N of impact, the ledger's EXCESS_TOL_J, one failure in a thousand).
STUDY_METRICS: dict[str, tuple[str, str, float]] = {
    "force_true_rmse_settled_n": ("true force RMSE, settled", "N", 0.05),
    "motion_mae_after_align_x_mm": ("motion MAE x after alignment", "mm", 0.1),
    "motion_mae_after_align_y_mm": ("motion MAE y after alignment", "mm", 0.1),
    "alignment_mean_deg": ("alignment error in contact", "deg", 0.1),
    "contact_loss_fraction": ("time out of contact", "fraction", 1e-3),
    "impact_peak_n": ("first-contact impact peak", "N", 1.0),
    "passivity_excess_j": ("energy beyond the tanks", "J", passivity.EXCESS_TOL_J),
    "failure": ("failure (1 - success)", "fraction", 1e-3),
}


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """d = ablation - base over n paired environments (lower is better for every metric)."""

    n: int
    mean: float
    ci_low: float
    ci_high: float
    median: float
    n_worse: int  # d > 0
    n_better: int  # d < 0
    base_mean: float
    other_mean: float
    resolution: float = 0.0  # |mean| at or below this is "no change" (STUDY_METRICS)

    @property
    def verdict(self) -> str:
        """ "worse" / "better" when the CI excludes 0 on that side and the mean exceeds the
        resolution, else "no change"."""
        if self.n and self.ci_low > 0 and self.mean > self.resolution:
            return "worse"
        if self.n and self.ci_high < 0 and -self.mean > self.resolution:
            return "better"
        return "no change"


def _value(row: Mapping[str, Any], column: str) -> float:
    if column == "failure":
        return 0.0 if row.get("success") else 1.0
    v = row.get(column)
    return float(v) if isinstance(v, int | float) else math.nan


def _usable(row: Mapping[str, Any], column: str) -> bool:
    """A row counts for a metric if the environment ran (failure counts every one that ran;
    the other metrics only those without a loop failure)."""
    if row.get("setup_failed") or row.get("chunk_crashed"):
        return False
    return column == "failure" or not row.get("failed", True)


def bootstrap_mean_ci(
    values: np.ndarray, *, n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(mean, ci_low, ci_high) of the mean of `values` (k,) (finite): the percentile
    bootstrap, `n_boot` resamples of the k values with replacement, seeded (the same numbers
    for the same inputs). nan for k = 0; for k = 1 the interval is the value itself."""
    v = np.asarray(values, float)
    if v.size == 0:
        return math.nan, math.nan, math.nan
    if not (isinstance(n_boot, int) and n_boot >= 1 and 0 < level < 1):
        raise AblationError(f"need n_boot >= 1 and level in (0, 1), got {n_boot}, {level}")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (n_boot, v.size))].mean(axis=1)
    q = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [q, 1.0 - q])
    return float(v.mean()), float(lo), float(hi)


def paired_difference(
    base_rows: list[Mapping[str, Any]],
    other_rows: list[Mapping[str, Any]],
    column: str,
    *,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> PairedDifference:
    """The paired difference of `column` between rows of the same environments (by "index")."""
    base = {r["index"]: r for r in base_rows if _usable(r, column)}
    pairs = [
        (_value(base[r["index"]], column), _value(r, column))
        for r in other_rows
        if r["index"] in base and _usable(r, column)
    ]
    a = np.asarray([p for p in pairs if math.isfinite(p[0]) and math.isfinite(p[1])], float)
    res = STUDY_METRICS[column][2] if column in STUDY_METRICS else 0.0
    if a.size == 0:
        nan = math.nan
        return PairedDifference(0, nan, nan, nan, nan, 0, 0, nan, nan, res)
    d = a[:, 1] - a[:, 0]
    _, lo, hi = bootstrap_mean_ci(d, n_boot=n_boot, level=level, seed=seed)
    return PairedDifference(
        n=int(d.size), mean=float(d.mean()), ci_low=float(lo), ci_high=float(hi),
        median=float(np.median(d)), n_worse=int((d > 0).sum()), n_better=int((d < 0).sum()),
        base_mean=float(a[:, 0].mean()), other_mean=float(a[:, 1].mean()), resolution=res,
    )  # fmt: skip


def compare(
    results: Mapping[str, list[Mapping[str, Any]]],
    *,
    base: str = BASE,
    metrics: tuple[str, ...] = tuple(STUDY_METRICS),
    group_by: str | None = None,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, PairedDifference]]]:
    """{group: {variant: {metric: PairedDifference}}} of every variant against `base`; group
    "all" plus, with group_by (a row column such as "kind" or "scenario"), one per value."""
    if base not in results:
        raise AblationError(f"the results have no base variant {base!r}: {tuple(results)}")
    groups: dict[str, Any] = {"all": None}
    if group_by is not None:
        for g in sorted({str(r.get(group_by)) for r in results[base]}):
            groups[g] = g
    out: dict[str, dict[str, dict[str, PairedDifference]]] = {}
    for name, g in groups.items():
        sel = (lambda rows: rows) if g is None else (
            lambda rows, g=g: [r for r in rows if str(r.get(group_by)) == g]
        )  # fmt: skip
        out[name] = {
            v: {
                m: paired_difference(sel(results[base]), sel(rows), m, n_boot=n_boot, seed=seed)
                for m in metrics
            }
            for v, rows in results.items()
            if v != base
        }
    return out


@dataclasses.dataclass(frozen=True)
class ParamsComparison:
    """Two gain sets on the same environments: `table` is `compare`'s {group: {names[1]:
    {metric: PairedDifference}}} (d = names[1] - names[0]), `rows` the batch rows of each."""

    names: tuple[str, str]
    table: dict[str, dict[str, dict[str, PairedDifference]]]
    rows: dict[str, list[dict[str, Any]]]

    def markdown(self, group: str = "all") -> str:
        """`markdown` of one group, the difference named names[1] - names[0]."""
        return markdown(self.table, group, difference=f"{self.names[1]} - {self.names[0]}")


def compare_params(
    params_a: Any,
    params_b: Any,
    config: Any,
    *,
    names: tuple[str, str] = ("a", "b"),
    metrics: tuple[str, ...] = tuple(STUDY_METRICS),
    group_by: str | None = "kind",
    n_boot: int = 2000,
    seed: int = 0,
    progress: bool = False,
) -> ParamsComparison:
    """Two gain sets (`ControllerParams`) compared on the same environments, paired.

    config: a `batch.BatchConfig` (n, seed, kinds, stratify, vision, contact, duration, ...);
    each gain set runs it with only `params` replaced, so environment i is the same surface,
    start pose and noise for both (it depends on (seed, i) alone). Each metric is compared
    environment by environment, d_i = metric_i(b) - metric_i(a), lower is better (the
    ablation study's statistics: mean with its bootstrap CI, median, counts worse / better;
    `paired_difference`), over all environments and per `group_by` value (the surface
    kind by default; None: all only). For rows already computed use `compare({"a": rows_a,
    "b": rows_b}, base="a")`."""
    from vaufic_jax.controller import require_params

    require_params(params_a, "ablation.compare_params(params_a, ...)")
    require_params(params_b, "ablation.compare_params(params_b, ...)")
    if len(names) != 2 or names[0] == names[1]:
        raise AblationError(f"names must be two distinct names, got {names!r}")
    configs = {names[0]: dataclasses.replace(config, params=params_a),
               names[1]: dataclasses.replace(config, params=params_b)}  # fmt: skip
    rows = run_variants(configs, progress=progress)
    table = compare(
        rows, base=names[0], metrics=metrics, group_by=group_by, n_boot=n_boot, seed=seed
    )
    return ParamsComparison(names=tuple(names), table=table, rows=rows)


def variants(names: tuple[str, ...] | None = None) -> dict[str, ControllerOptions]:
    """The study's variants (`experiment.ABLATIONS`, VA-UFIC first); names selects some."""
    names = tuple(ABLATIONS) if names is None else (BASE, *[n for n in names if n != BASE])
    unknown = [n for n in names if n not in ABLATIONS]
    if unknown:
        raise AblationError(f"unknown ablations {unknown}; known: {tuple(ABLATIONS)}")
    return {n: ABLATIONS[n] for n in names}


def ablation_configs(config, names: tuple[str, ...] | None = None) -> dict[str, Any]:
    """{variant: `config` with that variant's controller options} (`variants`)."""
    return {n: dataclasses.replace(config, options=o) for n, o in variants(names).items()}


def run_variants(configs: Mapping[str, Any], *, progress: bool = True) -> dict[str, list]:
    """{name: rows} of `batch.evaluate` for each named `BatchConfig` (one program cache: a
    program two variants share compiles once). Give them the same n, seed, kinds and jitter
    and their rows pair environment by environment."""
    from vaufic_jax import batch

    cache = batch.ProgramCache()
    return {
        name: batch.evaluate(cfg, cache=cache, progress=progress)[0]
        for name, cfg in configs.items()
    }


@dataclasses.dataclass(frozen=True)
class ScenarioStudy:
    """The named scenarios (`scenarios.SCENARIOS`) as a paired study: each scenario in
    `replicates` copies, its start pose jittered uniformly (+-jitter_xy_m along x and y,
    +-jitter_tilt_deg of tilt; seeded) and its torque-sensor noise drawn per copy, so that a
    difference between variants can be told from the scatter of a scenario's outcome. All
    run `duration_s` (one compiled program per variant)."""

    replicates: int = 16
    seed: int = 0
    jitter_xy_m: float = 0.002
    jitter_tilt_deg: float = 2.0
    observer_noise_nm: float = 0.05  # as batch.DEFAULT_OBSERVER_NOISE_NM
    vision: str = "oracle"
    contact: str = "smooth"
    duration_s: float = 20.0


def run_scenarios(
    study: ScenarioStudy,
    names: tuple[str, ...] | None = None,
    variant_names: tuple[str, ...] | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """{variant: rows} of the scenarios' replicates (columns as the batch rows: metrics,
    ledger, reasons, success; plus "scenario" and "replicate"), every variant on the same
    replicates (index = scenario position x replicates + replicate)."""
    import jax
    import jax.numpy as jnp

    from vaufic_jax import experiment, robot, rollout, sensing
    from vaufic_jax.batch import SuccessCriteria, checks
    from vaufic_jax.scenarios import SCENARIOS

    names = tuple(SCENARIOS) if names is None else names
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or study.replicates < 1:
        raise AblationError(f"unknown scenarios {unknown} (known {tuple(SCENARIOS)}) or "
                            f"replicates {study.replicates} < 1")  # fmt: skip
    rng = np.random.default_rng(study.seed)
    obs = sensing.observer_params(noise_std_nm=study.observer_noise_nm)
    envs, meta, skipped = [], [], []
    for k, name in enumerate(names):
        sc = SCENARIOS[name]
        surface, params, policy = sc.surface(), sc.make_params(), sc.make_policy()
        model = experiment.model_for(surface)
        for r in range(study.replicates):
            dx, dy = rng.uniform(-study.jitter_xy_m, study.jitter_xy_m, 2)
            dt = rng.uniform(-study.jitter_tilt_deg, study.jitter_tilt_deg)
            x, y = sc.start.xy_s
            start = dataclasses.replace(sc.start, xy_s=(x + dx, y + dy),
                                        tilt_deg=sc.start.tilt_deg + dt)  # fmt: skip
            index = k * study.replicates + r
            row_meta = dict(index=index, scenario=name, replicate=r, kind=name)
            try:
                scene = experiment.make_scene(model, surface, start, observer=obs)
            except robot.UnreachableError as e:
                skipped.append(dict(row_meta, setup_failed=True, setup_error=str(e)))
                continue
            lim = checks.limits(SuccessCriteria(), params)
            envs.append((params, scene, policy, lim))
            meta.append(row_meta)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    p, s, pol, lim = (stack([e[i] for e in envs]) for i in range(4))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(study.seed), i))(
        jnp.asarray([m["index"] for m in meta])
    )
    m = rollout.put_model(robot.load_model())
    out = {}
    for vname, opts in variants(variant_names).items():
        config = rollout.LoopConfig(duration_s=study.duration_s, vision=study.vision,
                                    options=opts, contact=study.contact)  # fmt: skip

        def one(p, s, pol, k, lim, config=config):
            return checks.device_row(rollout.rollout(p, s, pol, k, model=m, config=config), lim)

        got = jax.device_get(jax.jit(jax.vmap(one))(p, s, pol, keys, lim))
        rows = []
        for i, mt in enumerate(meta):
            row = {c: v[i].item() for c, v in got.items()}
            rows.append(dict(mt, setup_failed=False, chunk_crashed=False, **row))
        out[vname] = rows + [dict(x) for x in skipped]
    return out


def to_json(table: dict[str, dict[str, dict[str, PairedDifference]]]) -> dict:
    """The comparison as JSON-able data (NaN as None), with each verdict."""

    def f(x):
        return None if isinstance(x, float) and not math.isfinite(x) else x

    return {
        g: {
            v: {m: {**{k: f(x) for k, x in dataclasses.asdict(d).items()}, "verdict": d.verdict}
                for m, d in ms.items()}
            for v, ms in vs.items()
        }
        for g, vs in table.items()
    }  # fmt: skip


def markdown(
    table: dict[str, dict[str, dict[str, PairedDifference]]],
    group: str = "all",
    difference: str = "ablation - VA-UFIC",
) -> str:
    """One table per group: rows = metrics, columns = variants; each cell the mean paired
    difference [CI], marked worse / better where the CI excludes 0."""
    vs = table[group]
    names = list(vs)
    mark = {"worse": " **worse**", "better": " *better*", "no change": ""}
    lines = [
        f"| metric ({difference}) | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for m, (label, unit, _) in STUDY_METRICS.items():
        if m not in vs[names[0]]:
            continue
        cells = []
        for v in names:
            d = vs[v][m]
            cells.append(
                "n/a" if d.n == 0
                else f"{d.mean:+.3g} [{d.ci_low:+.3g}, {d.ci_high:+.3g}]{mark[d.verdict]}"
            )  # fmt: skip
        lines.append(f"| {label} [{unit}] | " + " | ".join(cells) + " |")
    return "\n".join(lines)
