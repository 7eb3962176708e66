"""UI panels."""
classes = ()
