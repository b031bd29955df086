"""Training, one concept per module; :mod:`efold_lib.train` is the one import users need (it re-exports these)."""
