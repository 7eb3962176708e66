"""Thin Blender adapters: read the world and meshes, cast rays, write attributes."""
