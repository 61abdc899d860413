"""Plugins: the hook specifications (``spidp.plugins.hookspecs``), the plugin manager and its
registries (``spidp.plugins.manager``: ``skills()``, ``frontends()``, ``objectives()``,
``get_plugin_manager()``), the built-in frontends and objectives. The package imports none of
them itself: the hook specifications are read by ``spidp.skill`` while the manager is still
loading the built-in skills that import it."""
