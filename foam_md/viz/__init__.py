"""Pictures: deformed bubble meshes, rendered scenes and plots of run outputs."""
