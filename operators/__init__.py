"""Operators: one module per operator; they orchestrate the bake engine, the Blender adapters and core only."""
from . import bake, clear, export, relight, toggle, use_in_material, world_rotation

classes = (*bake.classes, *relight.classes, *toggle.classes, *clear.classes,
           *use_in_material.classes, *world_rotation.classes, *export.classes)
