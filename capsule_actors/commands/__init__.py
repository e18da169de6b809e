"""CLI commands, one module each; see :mod:`capsule_actors.cli`."""
