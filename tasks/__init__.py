"""Prefect adapters around trajectory_lib: paths in, paths out, caching, retries."""
