"""Adds the Hydra config folders that atlas plugins declare (entry-point group ``atlas.configs``)."""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class AtlasPluginSearchPath(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        from atlas.runtime.registry import plugin_config_search_paths

        for path in plugin_config_search_paths():
            search_path.append(provider="atlas-plugin", path=path)
