"""Datasets of exact optimal controls: build (resumable, parallel), load, describe, check.

A dataset is a directory with ``dataset.json`` and Parquet part files under ``parts/``
(``parts/part-00000.parquet``, ...; pandas, polars, DuckDB and Dask read that folder, or the
glob ``parts/*.parquet``, directly). Part ``k`` holds
samples ``[k P, (k+1) P)`` (``P`` = ``part_size``), one row per (sample, horizon, solver):

=============  =========================  ==================================================
column         type                       meaning
=============  =========================  ==================================================
sample_id      int64                      sample index (``--points``: 0-based line index)
point_id       string (``--points`` only) the line's ``id`` (null when absent)
horizon        int32                      N
solver         string                     solver name
x0             list<double> (n_x)         initial state
ref            list<list<double>> (N,n_r) r_1..r_N of this N-step problem
u              list<list<double>> (N,n_u) the full optimal sequence u_0..u_{N-1}
x              list<list<double>> (N+1,n_x) its model rollout x_0..x_N
cost           double                     V = sum of the problem's stage costs
status         string                     the solver's return status
success        bool                       the solver's own word (failed rows are kept)
verdict        string                     the harness's: optimal, uncertified, infeasible,
                                          solver_failed (:mod:`harness.solvers.certificate`)
primal_infeasibility, stationarity, complementarity
               double                     the certificate's residuals (NaN: no solution)
retried        bool                       the first start was not certified; others were tried
starts         int32                      starts tried (:mod:`harness.solvers.starts`: the previous
                                          horizon's optimum, cold, constant levels, single
                                          shooting, then neighbouring horizons' solutions)
start          string                     the start that gave the kept solution
start_gap      double                     (V_first - V) / max(1, |V|): how much the kept
                                          solution beat the first start (NaN: the first start
                                          was not certified)
local_optimum  bool                       certified, but a neighbouring horizon's solution cut
                                          or extended to N costs less (the re-solve from it did
                                          not do better): loads treat the row as failed
iterations     int32                      solver iterations (summed over the starts)
solve_time_s   double                     time inside solver calls, every start
=============  =========================  ==================================================

Parts are written by the client only, atomically (temporary name, fsync, rename), and the
manifest is rewritten the same way after each part, so a build killed at any moment resumes
with the same command and ends with exactly the rows of an uninterrupted build.

Modules, by job: :mod:`~harness.dataset.schema` (the columns above, :class:`DatasetError`),
:mod:`~harness.dataset.points` (JSON Lines points), :mod:`~harness.dataset.worker` (solve and
retry, in the workers), :mod:`~harness.dataset.store` (manifest, hashes, lock, crash recovery),
:mod:`~harness.dataset.build` (the build) and :mod:`~harness.dataset.load` (arrays, summary).
:mod:`~harness.mpc_cache` keeps verify's exact-MPC closed loops the same way.
"""

from harness.dataset.build import DEFAULT_PART_SIZE, build_dataset
from harness.dataset.load import DatasetArrays, check_dataset, describe, format_summary, load_dataset
from harness.dataset.points import PointLine, Points, iter_point_lines, read_points
from harness.dataset.schema import DatasetError, schema
from harness.dataset.store import (
    FORMAT,
    MANIFEST,
    PARTS,
    part_name,
    read_manifest,
    validate_manifest,
)
from harness.dataset.worker import solve_part, solve_point

__all__ = [
    "DEFAULT_PART_SIZE",
    "FORMAT",
    "MANIFEST",
    "PARTS",
    "DatasetArrays",
    "DatasetError",
    "PointLine",
    "Points",
    "build_dataset",
    "check_dataset",
    "describe",
    "format_summary",
    "iter_point_lines",
    "load_dataset",
    "part_name",
    "read_manifest",
    "read_points",
    "schema",
    "solve_part",
    "solve_point",
    "validate_manifest",
]
