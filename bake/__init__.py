"""The bake engine: settings, the bake job and its passes, parts, relighting.
Calls no bpy itself; reads and writes Blender data through blender/."""
