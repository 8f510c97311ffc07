"""Checks of datasets and policies; each returns a JSON-able report section."""
