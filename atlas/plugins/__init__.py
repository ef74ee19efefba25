"""Plugins: the contract checks a plugin author runs in their own tests (:mod:`.testing`).

The registries every part kind is chosen from live on the ground floor, in :mod:`atlas.runtime.registry`.
"""
