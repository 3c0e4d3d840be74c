"""The bundled SDFNet trainer: the only place that imports torch."""
