"""Prefect flows: they only order the steps (tasks/ does the work)."""
