"""Example atlas plugin: a ``normals`` head (surface normals from the decoded volumes).

Installing this distribution registers the head through the ``atlas.heads``
entry point and its YAML (``heads/normals.yaml``) through ``atlas.configs``;
then ``python train.py heads=[tsdf,normals]`` trains it.
"""
