"""The only place that imports bpy: scene building and the persistent render worker."""
