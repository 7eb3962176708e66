"""Operators: one module per operator; they orchestrate adapters and core only."""
from . import bake, clear, relight, toggle

classes = (*bake.classes, *relight.classes, *toggle.classes, *clear.classes)
