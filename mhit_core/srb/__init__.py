"""mhit_core.srb."""
