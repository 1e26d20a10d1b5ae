"""Start-up trims for the fleet's long-running processes (one agent per robot: its memory counts).

`skip_pydantic_plugin_scan()`, called before the first pydantic model is built (the top of an
entry point, before it imports shared.fleetfile or shared.messages): pydantic looks for plugins
when it builds its first validator, and the module that does it (pydantic.plugin._loader) imports
importlib.metadata at its top, which pulls in email, zipfile, csv and more: 3.3 MB of resident
memory per process on CPython 3.11, and a scan of every installed distribution's metadata. The
fleet uses no pydantic plugin, so this puts a stand-in for that module in sys.modules whose
`get_plugins()` returns none, which is what pydantic's own PYDANTIC_DISABLE_PLUGINS=__all__ makes
the real one return (also set here, for any child process). Any other name asked of the stand-in
loads the real module, so a pydantic that needs more from it gets it, at the old cost.
"""

from __future__ import annotations

import importlib
import os
import sys
import types

LOADER = "pydantic.plugin._loader"


def _stand_in() -> types.ModuleType:
    mod = types.ModuleType(LOADER, "stand-in for pydantic's plugin loader: no plugins (shared.lean)")

    def get_plugins() -> tuple:
        return ()

    def __getattr__(name: str):
        if name.startswith("__") and name.endswith("__"):  # the import system probing (__path__, ...)
            raise AttributeError(name)
        if sys.modules.get(LOADER) is mod:
            del sys.modules[LOADER]
        return getattr(importlib.import_module(LOADER), name)

    mod.get_plugins = get_plugins
    mod.__getattr__ = __getattr__
    return mod


def skip_pydantic_plugin_scan() -> bool:
    """Install the stand-in (module docstring); False when pydantic already loaded its own or the
    environment asks for plugins (PYDANTIC_DISABLE_PLUGINS set to something else)."""
    wanted = os.environ.get("PYDANTIC_DISABLE_PLUGINS")
    if wanted not in (None, "__all__", "1", "true") or LOADER in sys.modules:
        return False
    os.environ["PYDANTIC_DISABLE_PLUGINS"] = "__all__"
    sys.modules[LOADER] = _stand_in()
    return True
