"""Experiments built from recorded ``harness`` commands: ``reproduce`` (the paper) and ``suite`` (every
problem x every learned policy), with the reports written from their files alone.

``pipeline`` runs and records stages, ``stages`` builds them, ``layout`` names their files,
``records`` reads those files as data, ``claims`` judges the paper's claims once for every report,
``markers`` splices generated blocks into reports and READMEs.
"""
