"""UI panels; they draw settings and call operators, nothing else."""
from . import object_data, view3d, world

classes = (*world.classes, *object_data.classes, *view3d.classes)
