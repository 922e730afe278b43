"""The package's error base class.

Every error vaufic_jax raises for a domain reason (a parameter outside the paper's law, an
unreachable start pose, an inconsistent loop or batch configuration, ...) derives from
`Error`, so research code can catch all of them at once::

    try:
        params = vaufic_jax.controller.make_params(C_m=-1.0)
    except vaufic_jax.Error as e:
        ...

Each domain error also keeps the builtin base it describes (`ValueError` for bad inputs,
`RuntimeError` for a vision runner that is closed or timed out), so ``except ValueError``
keeps working. Errors are defined in the module they belong to (e.g.
`controller.InvalidParameterError`); `tests/repo/test_errors.py` checks that every one of them
derives from `Error`.
"""


class Error(Exception):
    """Base class of every domain error raised by vaufic_jax."""
