"""The experiment's table beside the thesis' Table 8.1: one column per figure, whatever the estimator's name."""

from __future__ import annotations

from assistloc_host.report.metrics import TrackMetrics
from assistloc_host.report.thesis_tables import TABLE_8_1, VARIANTS, format_table


def test_every_row_keeps_its_columns_under_the_heading():
    longest = max(VARIANTS, key=lambda v: len(VARIANTS[v]))
    rmse = {"odom_mag": 1.673, longest: 0.372}
    results = {"lead": {v: TrackMetrics(0.011, 0.095, 0.104, 0.096, r, 10) for v, r in rmse.items()}}
    lines = format_table("t", results, {"lead": "lead"}, TABLE_8_1).splitlines()
    head, rows = lines[1], lines[3:]
    assert len(rows) == 2 and all(VARIANTS[v] in "".join(rows) for v in rmse)
    end = head.index("RMSE") + len("RMSE")  # the RMSE figure ends under its heading on every row
    assert [row[end - 5:end] for row in rows] == ["1.673", "0.372"]
