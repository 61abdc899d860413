"""Plugins: the hook specifications, the plugin manager and its registries, the built-in
frontends. ``spidp.plugins.skills()``, ``frontends()``, ``objectives()`` and
``get_plugin_manager()`` are the manager's functions."""
from spidp.plugins.manager import (  # noqa: F401  (the registry functions, by their old path)
    AUTOLOAD_ENV, Frontend, PluginError, RegisteredObjective, RegisteredSkill, frontend_for, frontends,
    get_plugin_manager, objectives, plugin_listing, signature_table, skills)
