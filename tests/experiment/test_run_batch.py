"""Several surfaces wherever the API takes them: a list of single surfaces and its stack
(a `Surface` with fields (n,)) give the same scenes, environments and trajectories."""

import vaufic_jax  # noqa: F401  (first: sets XLA flags before jax is imported)

# isort: split
import jax
import numpy as np
import pytest
from vaufic_jax.scenes import surfaces

from vaufic_jax import experiment

DURATION_S = 0.03  # 30 steps: the logic, not the physics


@pytest.fixture(scope="module")
def family():
    return [surfaces.paper_surface(), surfaces.cylinder(convex=False), surfaces.flat(0.02)]


def _equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_as_batch_and_as_list(family):
    stacked = surfaces.stack(family)
    assert surfaces.as_batch(stacked) is stacked
    _equal(surfaces.as_batch(family), stacked)
    _equal(surfaces.as_batch(tuple(family)), stacked)
    for a, b in zip(surfaces.as_list(stacked), family, strict=True):
        _equal(a, b)
    assert surfaces.as_list(family) == family
    with pytest.raises(surfaces.InvalidSurfaceError, match="got a single surface"):
        surfaces.as_batch(family[0], "experiment.run_batch")
    with pytest.raises(surfaces.InvalidSurfaceError, match="non-empty list"):
        surfaces.as_list([])
    with pytest.raises(surfaces.InvalidSurfaceError, match=r"items \[1\] are not single"):
        surfaces.as_list([family[0], stacked])


def test_scene_batch_same_for_list_and_stack(family):
    a = experiment.scene_batch(family)
    b = experiment.scene_batch(surfaces.stack(family))
    assert a.q0.shape == (3, 7)
    _equal(a, b)


@pytest.mark.slow
def test_run_batch_same_for_list_and_stack(family):
    """The vmapped rollout of a list and of its stack: bit-identical trajectories (the same
    program on the same inputs)."""
    kw = dict(vision="oracle", duration_s=DURATION_S)
    ta = experiment.run_batch(family, **kw)
    tb = experiment.run_batch(surfaces.stack(family), **kw)
    assert ta.t_s.shape == (3, 3)
    _equal(ta, tb)


def test_envs_from_surfaces_takes_a_list(family):
    """`batch.envs_from_surfaces` reads a list through `as_batch` (checked before any
    compile: a single surface is refused by name)."""
    from vaufic_jax.batch import envs_from_surfaces

    with pytest.raises(surfaces.InvalidSurfaceError, match="envs_from_surfaces takes several"):
        envs_from_surfaces(None, family[0], experiment.StartPose(), np.zeros((1, 2), np.uint32))
