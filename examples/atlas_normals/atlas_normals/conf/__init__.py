"""Hydra config folder of the plugin (``pkg://atlas_normals.conf``)."""
