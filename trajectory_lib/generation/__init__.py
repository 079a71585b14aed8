"""Conditional generation for a robot: decode, check feasibility, time-parameterise, export (SPEC 8)."""
