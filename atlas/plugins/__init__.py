"""Plugins: the registries every part kind is chosen from (:mod:`.registry`) and the contract checks a plugin author
runs in their own tests (:mod:`.testing`)."""
