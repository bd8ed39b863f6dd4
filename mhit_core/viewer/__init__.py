"""mhit_core.viewer."""
