"""Timing: the pytest-benchmark suite ``harness bench`` runs (``benchmarks/``), the reader of its JSON
(``runs``), the reports it writes (``report``: ``timing.md``; ``targets``: the performance targets and
scaling sweeps) and the per-problem batch-1 latency (``latency``)."""
