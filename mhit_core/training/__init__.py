"""mhit_core.training."""
