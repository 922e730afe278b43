"""One base class for the package's errors: every exception class defined in any vaufic_jax
module derives from `vaufic_jax.Error` and keeps its builtin base (ValueError, RuntimeError),
so ``except vaufic_jax.Error`` catches all of them and ``except ValueError`` still works.

The classes are discovered by importing every module, so a new error cannot be forgotten.
"""

import importlib
import inspect
import pkgutil

import pytest

import vaufic_jax
from vaufic_jax import controller
from vaufic_jax import scenes as vaufic_scenes

BUILTIN_BASES = (ValueError, RuntimeError, TypeError, KeyError, OSError)


def _modules() -> list[str]:
    names = ["vaufic_jax"]
    # vaufic_jax.scenes lives in scenes/ (a package-dir mapping): walk it separately.
    for pkg in (vaufic_jax, vaufic_scenes):
        names.append(pkg.__name__)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
    return sorted(set(names))


def _domain_errors() -> dict[str, type]:
    found = {}
    for name in _modules():
        module = importlib.import_module(name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            is_error = issubclass(obj, BaseException) and not issubclass(obj, Warning)
            if is_error and obj.__module__ == name:  # (warning categories are not errors)
                found[f"{name}.{obj.__qualname__}"] = obj
    return found


ERRORS = _domain_errors()


def test_discovery_finds_the_errors():
    assert len(ERRORS) >= 12, sorted(ERRORS)  # the twelve of today, at least
    assert "vaufic_jax.errors.Error" in ERRORS


@pytest.mark.parametrize("name", sorted(n for n in ERRORS if n != "vaufic_jax.errors.Error"))
def test_every_error_derives_from_the_package_error(name):
    cls = ERRORS[name]
    assert issubclass(cls, vaufic_jax.Error), f"{name} must derive from vaufic_jax.Error"
    assert issubclass(cls, BUILTIN_BASES), f"{name} must keep a builtin base {BUILTIN_BASES}"


def test_catch_them_at_once():
    with pytest.raises(vaufic_jax.Error):
        controller.make_params(C_m=-1.0)
    with pytest.raises(ValueError):  # the builtin base still catches it
        controller.make_params(C_m=-1.0)
    assert vaufic_jax.Error is vaufic_jax.errors.Error


def test_params_given_as_a_dict_say_what_to_pass():
    """Library functions that take ControllerParams name the function and the remedy."""
    from vaufic_jax import batch, experiment, rollout, tuning

    values = {"C_m": 1.2}
    fix = r"got dict: build them with controller\.make_params\(\*\*values\)"
    with pytest.raises(controller.InvalidParameterError, match=r"rollout\.rollout.*" + fix):
        rollout.rollout(values, None, None, None, model=None)
    with pytest.raises(controller.InvalidParameterError, match=r"experiment\.run\(.*" + fix):
        experiment.run(experiment.family_surfaces()["paper"], params=values)
    with pytest.raises(controller.InvalidParameterError, match=r"candidates\['tuned'\]"):
        tuning.heldout(tuning.TunerConfig(), {"tuned": values})
    with pytest.raises(batch.BatchConfigError, match="params must be ControllerParams"):
        batch.BatchConfig(params=values).validate()
