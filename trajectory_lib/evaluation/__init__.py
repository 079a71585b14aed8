"""Scoring trained CVAEs the way the paper and ISO 9283 do (SPEC 7): commands, sampling, tables, figures."""
