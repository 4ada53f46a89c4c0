"""Generated functions: basic APIs, function bundles, the safe loader, bundled ``paper`` and ``mdr``."""
