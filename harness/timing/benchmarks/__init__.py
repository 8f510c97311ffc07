"""pytest-benchmark timing suite (run by ``harness bench``; smoke-run once by ``make test``)."""
