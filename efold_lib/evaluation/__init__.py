"""Evaluation of policies on the environment, one concept per module (see :mod:`efold_lib.evaluate`, which gathers
their names): rollouts, trials, parallel engines, protocols, selection, reporting, and the CLI (not imported here)."""
