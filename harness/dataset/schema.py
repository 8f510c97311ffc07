"""The part files' Arrow schema (the columns are documented in :mod:`harness.dataset`) and the
one error every dataset module raises.

The schema is fixed here, not inferred from rows, so that every part and every reader agrees
on the types even when a part holds only failed solves.
"""

from __future__ import annotations

import pyarrow as pa

from harness.errors import HarnessError


class DatasetError(HarnessError):
    """A dataset that is missing, corrupt, incomplete, or was built with another spec."""


def schema(with_point_id: bool = False) -> pa.Schema:
    """The part files' Arrow schema (fixed, so every part and every reader agrees)."""
    matrix = pa.list_(pa.list_(pa.float64()))
    fields = [pa.field("sample_id", pa.int64())]
    if with_point_id:
        fields.append(pa.field("point_id", pa.string()))
    fields += [
        pa.field("horizon", pa.int32()),
        pa.field("solver", pa.string()),
        pa.field("x0", pa.list_(pa.float64())),
        pa.field("ref", matrix),
        pa.field("u", matrix),
        pa.field("x", matrix),
        pa.field("cost", pa.float64()),
        pa.field("status", pa.string()),
        pa.field("success", pa.bool_()),
        pa.field("verdict", pa.string()),
        pa.field("primal_infeasibility", pa.float64()),
        pa.field("stationarity", pa.float64()),
        pa.field("complementarity", pa.float64()),
        pa.field("retried", pa.bool_()),
        pa.field("starts", pa.int32()),
        pa.field("start", pa.string()),
        pa.field("start_gap", pa.float64()),
        pa.field("local_optimum", pa.bool_()),
        pa.field("iterations", pa.int32()),
        pa.field("solve_time_s", pa.float64()),
    ]
    return pa.schema(fields)
