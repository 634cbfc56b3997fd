"""The correspondence network, its training data, training and inference (never imports bpy)."""
