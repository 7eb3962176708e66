"""Reading and writing Blender data, one module per kind (world, geometry, materials,
storage, ...). Imports core/ only; never imports bake/, operators/ or panels/."""
