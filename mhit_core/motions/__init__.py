"""mhit_core.motions."""
