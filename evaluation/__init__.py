"""Evaluation tools for the CLI and tests: Cycles and exact references, the
error-against-time benchmark, the demo scene. Not imported at registration."""
