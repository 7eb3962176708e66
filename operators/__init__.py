"""Operators: one module per operator; they orchestrate adapters and core only."""
classes = ()
