"""The method, in plain numpy/scipy/torch: geometry, file formats, evaluation, and the
pipeline stages. Never imports bpy, and never imports ``model``."""
