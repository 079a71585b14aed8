"""The build's progress reporter: counts, rate, ETA; a rich bar on a terminal, log lines always."""

from __future__ import annotations

import logging

from flows.progress import BuildProgress


def test_progress_counts_grow_with_the_categories_and_end_in_one_line(caplog):
    logger = logging.getLogger("progress-test")
    with caplog.at_level(logging.INFO, logger="progress-test"):
        progress = BuildProgress(logger, log_every=0.0, terminal=True)
        progress.add_drawings(6)
        progress.batch_done(4, 3)
        progress.add_drawings(4)
        progress.batch_done(6, 6)
        progress.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0].startswith("progress: 4/6 drawings planned, 3 valid") and "ETA" in lines[0]
    assert lines[-1].startswith("progress: 10/10 drawings planned, 9 valid") and lines[-1].endswith(" s")
    assert progress.rate > 0
