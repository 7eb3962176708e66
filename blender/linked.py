"""Data linked from another .blend (a library), or a library override of it:
Blender lets a script change it in memory but never saves the change, so a bake
written there would be gone after the next save and reopen. Bake, Clear and Use
in Material refuse such data, saying where it comes from."""


def not_saved(idblock):
    """Why changes to ``idblock`` (a mesh, a material) would not be saved in this
    file, or None when they would."""
    if idblock is None:
        return None
    library = getattr(idblock, "library", None)
    if library is not None:
        return f"it is linked from the library '{library.filepath}'"
    override = getattr(idblock, "override_library", None)
    if override is not None:
        return "it is a library override, whose data Blender does not save"
    return None


def mesh_message(obj):
    """The one line for a mesh object whose mesh is not saved here, or None."""
    why = not_saved(obj.data)
    if why is None:
        return None
    return (f"Mesh '{obj.data.name}' of '{obj.name}': {why}, so a bake written there would not be "
            f"saved. Make it local (Object > Relations > Make Local > Selected Objects and Data) "
            f"or bake it in the library file")
